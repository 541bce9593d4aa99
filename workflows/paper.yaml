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
# The fine-tune (the paper's 300 episodes, read the same way: 600) runs 30 epochs (1,800), at 20 updates a
# cycle, and is where the policy learns to hold on arms it never trained on (the paper's own remedy:
# randomised dynamics and a policy that can infer them; benchmarks/reality_gap.py, docs/benchmarks.md):
# a third of its episodes apply each action a step late, the policy reads its last 2 actions, and its
# targets are 5-step returns, which carry a home start's reward, 40-60 steps on, back in a fifth of the updates.
name: paper
description: pretrain (PyBullet, 50 x 60 episodes) -> finetune (MuJoCo, 1,800 episodes) -> deploy -> explain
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
      # a quarter of every batch from the pretraining's replay (ours), so that the fine-tune keeps what PyBullet
      # taught; at half, those rows (an arm always on time) held it back on a late one (docs/benchmarks.md)
      agent: {epochs: 30, episodes_per_epoch: 60, updates_per_cycle: 20, lr_actor: 8.0e-4, lr_critic: 8.0e-4,
              upstream_replay_share: 0.25, n_step: 5, previous_actions: 2}
      task: {randomization: {enabled: true, action_delay_probability: 0.3}}
  deploy:
    kind: deploy
    needs: [finetune]
    params: {emulate: true}
  explain:
    kind: explain
    needs: [deploy]
