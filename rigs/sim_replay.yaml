# The sim arm alone, to replay recorded episodes on it: `teledemo replay` sends the robot's
# commands itself, so no input or mapper runs (the replay refuses a rig whose mapper does).
# Watch it in Foxglove: ws://127.0.0.1:8765 (bridge.port).
#   teledemo launch rigs/sim_replay.yaml
#   teledemo replay data/episode_000000.mcap --launch rigs/sim_replay.yaml

rig:
  name: sim_replay
  prefix: teledemo/replay       # its own: the default rig may run beside it
  robot_type: teledemo_sim_arm
  task: pick up the red cube

network: local
zenoh: {}

processes:
  - name: bridge
    restart: on-failure
  - name: sim_robot
    restart: on-failure
    realtime: {priority: 60}  # real-time: the control path preempts cameras, logger and the rest

sim_robot:                      # as in launch.yaml, the rig the episodes were recorded on
  model: arm_table
  rate_hz: 30
  physics_hz: 480
  command_timeout_s: 0.2
