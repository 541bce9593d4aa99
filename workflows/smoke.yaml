# The paper's graph with tiny budgets: checks the whole pipeline in well under two minutes.
name: smoke
description: pretrain (PyBullet) -> finetune (MuJoCo) -> deploy (emulator) -> explain (SHAP), tiny budgets
stages:
  pretrain:
    kind: train
    params:
      backend: pybullet
      agent: {epochs: 1, episodes_per_epoch: 4, updates_per_cycle: 5, test_episodes: 2, batch_size: 64}
      eval_episodes: 4
  finetune:
    kind: train
    needs: [pretrain]
    params:
      backend: mujoco
      agent: {epochs: 1, episodes_per_epoch: 2, updates_per_cycle: 5, test_episodes: 2, batch_size: 64,
              lr_actor: 8.0e-4, lr_critic: 8.0e-4, upstream_replay_share: 0.5}
      task: {randomization: {enabled: true}}
      eval_episodes: 4
  deploy:
    kind: deploy
    needs: [finetune]
    params:
      emulate: true
      episodes:
        - {start: home, lever_angle: 0.5, goal: -0.3}
        - {start: home, lever_angle: -0.4, goal: 0.4, lever_position: [0.2, 0.05]}
      task: {horizon: 10}
  explain:
    kind: explain
    needs: [deploy]
    params:
      second_estimator: {max_evals: 100, background_samples: 10}
