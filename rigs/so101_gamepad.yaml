# An SO-101 follower driven from a gamepad, joint by joint, with one USB camera. A LeRobot
# arm has no kinematics in teledemo, so the mapper runs in joint-delta mode: each stick
# axis moves one joint, the triggers open and close the gripper.
#
# The port and id are yours: set them on the command line, e.g.
#   teledemo launch rigs/so101_gamepad.yaml \
#     --set lerobot_robot.port=/dev/ttyACM0 --set lerobot_robot.id=my_follower
# Check the file and your overrides without starting anything: add --check.
#
# The follower needs LeRobot's calibration file for its id; without it the driver stops
# and names the file and the command that makes it:
#   teledemo calibrate --robot so101_follower --port /dev/ttyACM0 --id my_follower
#
# Hold LB to move (the dead-man switch). A starts an episode, B stops it as a success,
# X discards it, Y labels it a failure.

rig:
  name: so101_gamepad
  prefix: teledemo/so101_gamepad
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
  - name: lerobot_robot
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
  - name: input
    restart: on-failure
    realtime: {priority: 50}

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
  mode: joint-delta
  rate_hz: 50
  joint_scale: 45               # degrees per second at full deflection (gripper: 0..100 per s)
  # The follower's joints, in its order: every command names them, and the launcher
  # checks them against the robot type. Sticks: lx pan, ly lift, ry elbow, rx wrist flex,
  # d-pad up/down wrist roll; the triggers move gripper_joint.
  joint_names: [shoulder_pan.pos, shoulder_lift.pos, elbow_flex.pos, wrist_flex.pos,
                wrist_roll.pos, gripper.pos]
  gripper_joint: gripper.pos
  smoothing: ema
  smoothing_strength: 0.3
  deadman: {gamepad: true}      # hold LB to move

input:
  device: gamepad
  rate_hz: 50
  gamepad: {path: auto, layout: xbox, deadzone: 0.1}
