# Learning from demonstrations (Nair et al. 2018) in the paper's workflow: the scripted oracle
# (envs/oracle.py) records episodes in PyBullet, half of them starting grasping as training episodes do; the
# pretrain draws a share of every batch from them (HER-relabelled like the rest) and clones the oracle's
# actions where its critic rates them above its own (the Q-filter), on 300 training episodes; then the
# a MuJoCo fine-tune, deploy and explain. Unset parameters take the defaults of AgentConfig,
# DemonstrationConfig and TaskConfig (the paper's, and ours for the demonstrations).
name: demos
description: >-
  demonstrate (PyBullet, 100 oracle episodes) -> pretrain (PyBullet, 10 x 30 episodes, with them) ->
  finetune (MuJoCo, 900 episodes) -> deploy -> explain
stages:
  demonstrate:
    kind: demonstrate
    params:
      backend: pybullet
      demonstrations: {episodes: 100}
  pretrain:
    kind: train
    needs: [demonstrate]
    params:
      backend: pybullet
      # a quarter of every batch from the demonstrations, cloned where the critic prefers them
      agent: {epochs: 10, episodes_per_epoch: 30, demonstrations: {batch_share: 0.25, bc_weight: 1.0}}
  finetune:
    kind: train
    needs: [pretrain]
    params:
      backend: mujoco
      # half of every batch from the pretraining's replay (ours): the fine-tune keeps what PyBullet taught
      agent: {epochs: 15, episodes_per_epoch: 60, updates_per_cycle: 20, lr_actor: 8.0e-4, lr_critic: 8.0e-4,
              upstream_replay_share: 0.5}
      task: {randomization: {enabled: true}}
  deploy:
    kind: deploy
    needs: [finetune]
    params: {emulate: true}
  explain:
    kind: explain
    needs: [deploy]
