# Remman & Lekkas, as a workflow: pretrain in PyBullet, fine-tune in MuJoCo (the paper's Gazebo), deploy on
# the arm (or its emulator), explain with SHAP. Unset parameters take the defaults of AgentConfig and
# TaskConfig, which are the paper's (SPEC §2).
name: paper
description: pretrain (PyBullet, 50 x 30 episodes) -> finetune (MuJoCo, 300 episodes) -> deploy -> explain
stages:
  pretrain:
    kind: train
    params:
      backend: pybullet
      agent: {epochs: 50, episodes_per_epoch: 30, lr_actor: 1.0e-3, lr_critic: 1.0e-3}
  finetune:
    kind: train
    needs: [pretrain]
    params:
      backend: mujoco
      # half of every batch from the pretraining's replay (ours): the fine-tune then keeps what PyBullet taught
      agent: {epochs: 10, episodes_per_epoch: 30, lr_actor: 8.0e-4, lr_critic: 8.0e-4, upstream_replay_share: 0.5}
      task: {randomization: {enabled: true}}
  deploy:
    kind: deploy
    needs: [finetune]
    params: {emulate: true}
  explain:
    kind: explain
    needs: [deploy]
