"""The learner (DDDQN, Rainbow) as small parts, for any env with the `agents.envs.LearnerEnv` interface.

* `agents.config`      - typed config parts (env, network, optimiser, replay, exploration, schedule).
* `agents.overrides`   - the one `--set key=value` parser; `agents.legacy` configs saved by older runs.
* `agents.presets`     - the paper's runs, `cpu`, `tiny`, `coverage`.
* `agents.envs`        - the env interface; the mapping env and the coverage gridworld behind it.
* `agents.networks`    - flax Q-networks (shallow / deep torso, dueling, noisy, C51).
* `agents.views`       - what the network sees, from the observation alone (egocentric views, value features).
* `agents.exploration` - epsilon-greedy / noisy acting with entropy-dependent epsilon (eq. 30).
* `agents.replay`      - compact rows, sum-tree and rank PER, n-step targets, IS weights.
* `agents.losses`      - double-Q TD, C51 projection and loss, eq. 23, eq. 31.
* `agents.learner`     - `make_train`: the parts composed into jitted acting, storing and learning.
* `agents.runs`        - the resumable training loop, run directories, trained policies.
* `agents.policies`    - baselines (lawn mower, random, greedy information gain, breaker, Q adapter).
* `agents.evaluation`  - the evaluation protocol of section 5; `agents.reports`, `agents.plots` its outputs.
* `agents.checkpoint`  - atomic, bitwise-exact checkpoints.

Import the submodules directly (e.g. `from agents import replay`); this
package file imports nothing so that `import agents` stays cheap.
"""
