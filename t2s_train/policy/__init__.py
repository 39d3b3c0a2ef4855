"""Exploration policy (issue 7, paper Section 3.3): grasp environment, DQN, baselines, evaluation.

- ``env``: ``Reconstructor`` (per object and grasp set: DDIM-sampled latent, diffusion loss, decoded
  T-SDF, Chamfer distance; all cached) and ``GraspEnv`` (state, masked actions, reward Eq. 5).
- ``agents``: the Q network, replay buffer, ε-greedy, and the policy registry (Random, Even, Oracle, RL).
- ``evaluate``: ``PolicyEvalConfig`` + ``run`` (``t2s-eval policy``): CD-ratio table, plots, gallery, CSV.
- ``t2s_train.recipes.policy``: ``PolicyTrainConfig`` + ``run`` (``t2s-train policy``, DQN Eq. 6).
"""
