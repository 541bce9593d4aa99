"""Budgets of seconds: the agent settings that learn the tiny goal env, and workflow stages that check the
pipeline without training it (what tests and their workflows share)."""

from lever_flow.agent.config import AgentConfig

# learns tests/point_env.py's PointGoalEnv to >= 0.9 success in a few seconds
LEARNS = AgentConfig(
    hidden_sizes=(64, 64),
    batch_size=128,
    epochs=12,
    episodes_per_epoch=10,
    updates_per_cycle=20,
    test_episodes=20,
    torch_threads=1,
)

# a pretrain of seconds (nothing learnt), a deploy of one short episode on the emulator
PRETRAIN_STAGE = """\
  pretrain:
    kind: train
    params:
      agent: {epochs: 1, episodes_per_epoch: 2, updates_per_cycle: 2, test_episodes: 1, batch_size: 16}
      eval_episodes: 2
      task: {horizon: 10}
"""
DEPLOY_STAGE = """\
  deploy:
    kind: deploy
    needs: [pretrain]
    params:
      episodes: [{start: home, lever_angle: 0.5, goal: -0.3}]
      task: {horizon: 5}
"""
