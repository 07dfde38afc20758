# An SO-101 follower alone, to replay recorded episodes on it: `teledemo replay` sends the
# robot's commands itself, so no input or mapper runs (the replay refuses a rig whose mapper
# does). The logger records the replay as an episode of its own when you start one.
#   teledemo launch rigs/so101_replay.yaml --set lerobot_robot.port=/dev/ttyACM0 \
#     --set lerobot_robot.id=my_follower
#   teledemo replay data/episode_000000.mcap --launch rigs/so101_replay.yaml \
#     --set lerobot_robot.port=/dev/ttyACM0 --set lerobot_robot.id=my_follower

rig:
  name: so101_replay
  prefix: teledemo/so101_replay
  robot_type: so101_follower
  task: replay

network: local
zenoh: {}
data_dir: data

processes:
  - name: logger
    restart: always
  - name: monitor
    restart: on-failure
  - name: lerobot_robot
    restart: on-failure
    # Not SCHED_FIFO: LeRobot 0.4.4's Feetech bus (scservo_sdk) polls the port while it
    # waits for a reply, and a real-time process polling there would keep the kernel's
    # tty work, which delivers the reply, off the CPU. A nice of -15 puts it ahead of
    # the cameras and the logger without that.
    realtime: {nice: -15}

lerobot_robot:                  # as in the rig the episodes were recorded on
  type: so101_follower
  port: /dev/ttyACM0            # --set lerobot_robot.port=...
  id: follower                  # --set lerobot_robot.id=...
  use_degrees: true
  rate_hz: 100
  max_joint_speed: 180
