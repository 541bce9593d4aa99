# Remman & Lekkas, as a workflow: pretrain in PyBullet, fine-tune in MuJoCo (the paper's Gazebo), deploy on
# the arm (or its emulator), explain with SHAP. Unset parameters take the defaults of AgentConfig and
# TaskConfig, which are the paper's table (lever_flow/agent/config.py, envs/task.py).
#
# The budget, as we read the paper: "50 epochs with 30 training episodes in each" counts cycles of the HER
# reference code, each of which collects 2 episodes, so an epoch is 60 episodes (3,000 in all), at the
# reference code's 40 updates a cycle (n_batches, which the paper does not fix). Measured by
# benchmarks/learning.py on the same 100 held-out episodes (docs/benchmarks.md): read as 1,500 episodes no
# seed reaches 0.95 (0.78-0.87); as 3,000 at 20 updates a cycle seeds 0-2 reach 0.98, 0.96, 0.98, but seed 0
# misses one of the paper's five test episodes; as 3,000 at 40 seeds 0-2 reach 0.99, 1.00, 0.99.
# The fine-tune (the paper's 300 episodes, read the same way: 600) runs 15 epochs (900), at 20 updates a
# cycle: at 10 the policy solved the paper's five in MuJoCo, but not from start poses a few mrad off, as
# the arm's reset leaves them (benchmarks/deploy_gap.py; randomised home poses train for them).
name: paper
description: pretrain (PyBullet, 50 x 60 episodes) -> finetune (MuJoCo, 900 episodes) -> deploy -> explain
stages:
  pretrain:
    kind: train
    params:
      backend: pybullet
      agent: {epochs: 50, episodes_per_epoch: 60, lr_actor: 1.0e-3, lr_critic: 1.0e-3}
  finetune:
    kind: train
    needs: [pretrain]
    params:
      backend: mujoco
      # half of every batch from the pretraining's replay (ours): the fine-tune then keeps what PyBullet taught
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
