# A trained policy drives the sim arm (docs/policies.md): the `policy` process is an input
# device that runs a LeRobot checkpoint at its dataset's fps; the mapper follows its joint
# targets with the safe engage, as it follows a leader arm. Start and stop episodes from the
# web console (https://127.0.0.1:8443) or `teledemo episode start|stop`.
#   teledemo launch rigs/sim_policy.yaml \
#     --set policy.policy.path=outputs/act/checkpoints/last/pretrained_model

rig:
  name: sim_policy
  prefix: teledemo/policy
  robot_type: teledemo_sim_arm
  task: pick up the red cube

network: local
zenoh: {}
data_dir: data

processes:
  - name: logger
    restart: always
  - name: monitor
    restart: on-failure
  - name: web
    restart: on-failure
  - name: sim_robot
    restart: on-failure
    realtime: {priority: 60, cpus: control}
  - name: camera_front
    module: cameras
    restart: on-failure
    realtime: {cpus: others}
  - name: camera_wrist
    module: cameras
    restart: on-failure
    realtime: {cpus: others}
  - name: mapper
    restart: on-failure
    realtime: {priority: 55, cpus: control}
  - name: policy                # inference: its own process, so a slow step never delays the driver
    module: input
    restart: on-failure
  # An operator who can take over (docs/policies.md): the keyboard under X11, for example.
  # - name: input
  #   restart: on-failure

logger:
  max_episodes: 0

sim_robot:                      # as in launch.yaml, the rig the demonstrations were recorded on
  model: arm_table
  rate_hz: 30
  physics_hz: 480
  command_timeout_s: 0.2

camera_front:
  model: arm_table
  cameras:
    - {name: front, width: 640, height: 480, rate_hz: 30, jpeg_quality: 90}

camera_wrist:
  model: arm_table
  cameras:
    - {name: wrist, width: 640, height: 480, rate_hz: 30, jpeg_quality: 90}

mapper:
  mode: joint-target            # the policy's joint targets and gripper
  rate_hz: 30

policy:
  device: policy
  rate_hz: 30
  policy:
    path: ""                    # a LeRobot checkpoint folder: --set policy.policy.path=...
    torch_device: cpu

# input:                        # the operator's device, with the process above
#   device: keyboard
