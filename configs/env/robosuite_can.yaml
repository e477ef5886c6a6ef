# RoboSuite PickPlaceCan (Panda, OSC_POSE) for lerobot-eval (--env.type=robosuite). Use as the evaluation config:
#   lerobot-eval --config_path=configs/env/robosuite_can.yaml --policy.path=CKPT [--output_dir=DIR]
# or with flags only:
#   lerobot-eval --policy.path=CKPT --env.type=robosuite --env.task=PickPlaceCan --eval.n_episodes=25 --eval.batch_size=5 --seed=0
# Any field can be overridden on the command line (e.g. --env.obs_type=state+pixels --env.episode_length=300).
# Observations use the layout of gralp-collect / gralp-convert robosuite|robomimic: observation.state (9),
# observation.environment_state (14), optionally observation.images.agentview (84x84).
env:
  type: robosuite
  task: PickPlaceCan         # Lift | PickPlaceCan
  robot: Panda
  controller: OSC_POSE       # 7-dim delta actions in [-1, 1]
  fps: 20                    # RoboSuite control frequency (Hz) = dataset fps = video fps
  episode_length: 400        # steps before truncation (null: Lift 200, PickPlaceCan 400)
  obs_type: state            # state | state+pixels (adds the agentview camera)
  camera_name: agentview
  observation_height: 84
  observation_width: 84
  render_camera: agentview   # camera of the eval videos
  visualization_height: 256  # eval video frames
  visualization_width: 256
  dense_reward: false        # true: RoboSuite's staged shaping instead of the sparse 1-on-success reward
eval:
  n_episodes: 25
  batch_size: 5
  use_async_envs: false      # true: one forkserver worker process per env
seed: 0
