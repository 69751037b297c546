"""Learning agents for underwater mapping: building blocks for DDDQN and Rainbow.

* `agents.networks` - flax Q-networks (shallow / deep torso, dueling, noisy, C51).
* `agents.replay`   - device-array replay: storage, sum-tree PER, rank PER, n-step.
* `agents.losses`   - double-Q TD, C51 projection and loss, eq. 23 and eq. 31.

Import the submodules directly (e.g. `from agents import replay`); this
package file imports nothing so that `import agents` stays cheap.
"""
