"""DDPG + Hindsight Experience Replay on TorchRL: config, normaliser, networks, HER replay, loss, training."""
