# SAC hyperparameters of UTurn-v0 for the RL Baselines3 Zoo (rl_zoo3): agents.config.TrainConfig's defaults.
#   python -m rl_zoo3.train --algo sac --env UTurn-v0 --gym-packages uturn_env \
#       --conf-file agents/zoo/sac.yml --env-kwargs tyre:4 layout:"'awd'"
# The cell (tyre 1-4, layout awd / fwd / rwd) comes from --env-kwargs; agents/recipes.toml's per-cell blocks change
# only n_timesteps (4-awd: 100000), pass it with -n. The zoo uses one DummyVecEnv of n_envs cars, where train.py uses
# the native batched env: the same transitions, per step and per update.
UTurn-v0:
  n_timesteps: 80000           # environment steps, summed over n_envs
  policy: 'MlpPolicy'
  n_envs: 4
  learning_rate: !!float 7e-4
  buffer_size: 300000
  batch_size: 256
  gamma: 0.99
  tau: 0.01
  learning_starts: 2000
  train_freq: 1                # one vectorised step (n_envs transitions) ...
  gradient_steps: 2            # ... then two gradient steps: 0.5 updates per transition
  ent_coef: 'auto_0.1'
  target_entropy: -2.0
  policy_kwargs: "dict(net_arch=[128, 128])"
  env_wrapper: agents.zoo.RandomStarts   # train on uturn_env.RANDOM_START (TrainConfig: random_starts = True)
