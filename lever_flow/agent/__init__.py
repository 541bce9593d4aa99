"""DDPG + Hindsight Experience Replay on TorchRL: config, normaliser, networks, HER replay, loss, the agent,
its checkpoints and the training loop."""
