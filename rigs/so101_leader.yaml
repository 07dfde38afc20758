# A leader-follower SO-101 rig: a LeRobot SO-101 leader arm (input device `leader`) moves a
# LeRobot SO-101 follower (process lerobot_robot) joint by joint, with one USB camera.
#
# The ports and ids are yours: set them on the command line, e.g.
#   teledemo launch rigs/so101_leader.yaml \
#     --set lerobot_robot.port=/dev/ttyACM0 --set lerobot_robot.id=my_follower \
#     --set input.leader.port=/dev/ttyACM1 --set input.leader.id=my_leader
# Check the file and your overrides without starting anything: add --check.
#
# Both arms need LeRobot's calibration file for their id (the same file `lerobot-calibrate`
# makes); without it the process stops and names the file and the command that makes it:
#   teledemo calibrate --robot so101_follower --port /dev/ttyACM0 --id my_follower
#   teledemo calibrate --teleop so101_leader --port /dev/ttyACM1 --id my_leader
#
# Start and stop episodes from another terminal: teledemo episode start / stop --success
# (rigs/so101_gamepad.yaml has them on the pad's buttons).

rig:
  name: so101_leader
  prefix: teledemo/so101_leader
  robot_type: so101_follower
  task: pick up the cube

network: local
zenoh: {}
data_dir: data

processes:
  - name: logger
    restart: always
  - name: monitor
    restart: on-failure
  - name: lerobot_robot         # the follower, driven through LeRobot's own SOFollower
    restart: on-failure
    # Not SCHED_FIFO: LeRobot 0.4.4's Feetech bus (scservo_sdk) polls the port while it
    # waits for a reply, and a real-time process polling there would keep the kernel's
    # tty work, which delivers the reply, off the CPU. A nice of -15 puts it ahead of
    # the cameras and the logger without that.
    realtime: {nice: -15}
  - name: camera_front
    module: cameras
    restart: on-failure
  - name: mapper
    restart: on-failure
    realtime: {priority: 55}
  - name: input                 # the leader arm
    restart: on-failure
    realtime: {nice: -15}         # as lerobot_robot: LeRobot's bus code

lerobot_robot:
  type: so101_follower          # any LeRobot robot type; the keys below it are LeRobot's own
  port: /dev/ttyACM0            # --set lerobot_robot.port=...
  id: follower                  # names the calibration file: <calibration dir>/<id>.json
  use_degrees: true             # joints in degrees (the gripper is 0..100 either way)
  rate_hz: 100
  max_joint_speed: 180          # degrees per second at most, whatever the mapper sends

camera_front:
  cameras:
    # an OpenCV camera: a device index, a /dev/video path, a file or an rtsp:// URL
    - {name: front, source: "0", width: 640, height: 480, rate_hz: 30, fourcc: MJPG}

mapper:
  mode: joint-target            # follower targets from the leader's joints, by name
  rate_hz: 100                  # least command rate; each leader reading is sent at once
  engage_distance: 5            # degrees: follow at once only if every joint is this close
  engage_speed: 20              # else the follower moves to the leader at this many deg/s
  leader_timeout_s: 0.1         # no leader reading for this long: the follower holds
  # The SO-101 leader and follower have the same joint names, so no joint_map is needed.
  # A joint mounted the other way round, or off by a fixed angle:
  # joint_signs: {wrist_roll.pos: -1}
  # joint_offsets: {wrist_flex.pos: 2.5}

input:
  device: leader
  leader:
    type: so101_leader          # any LeRobot teleoperator type; the keys below it are LeRobot's
    port: /dev/ttyACM1          # --set input.leader.port=...
    id: leader
    use_degrees: true           # must match the follower's units (the launcher checks)
    rate_hz: 100                # bus reads per second at most
