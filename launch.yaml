# The default rig: a simulated arm with two cameras, driven from the keyboard (X11).
# Processes start in this order and stop in reverse: input first, logger last, so an
# open episode is always closed cleanly. Each process reads the section named after it.
# Any key can be overridden: teledemo launch launch.yaml --set input.device=scripted

rig:
  name: default
  prefix: teledemo/default      # every topic is <prefix>/<topic>; one prefix per rig on a LAN
  robot_type: teledemo_sim_arm
  task: pick up the red cube
  operator: ""

# When a stream needs a look: the monitor warns live and the logger flags an episode
# for review with these same figures (common/sync.py: SyncThresholds).
sync:
  max_latency_ms: 1000          # stamp to receipt; past this a stream stalled on its way
  max_clock_offset_ms: 2        # a machine's clock off the launcher's (or drifting) by more

# Who can reach the rig (README: Several machines).
#   local: this machine only. Every process listens on 127.0.0.1; they meet on the
#          loopback ports 7448-7455, with no multicast and no router.
#   lan:   other machines too, as `zenoh:` says; needs credentials in `zenoh:`
#          (transport.auth.usrpwd, or mutual TLS), or allow_unauthenticated: true.
network: local

# Zenoh's own config keys. With network: local, what is left unset here is the loopback
# meeting point above; with network: lan, Zenoh's defaults (peer mode, multicast scouting).
zenoh: {}

data_dir: data

processes:
  - name: logger
    restart: always
  - name: monitor
    restart: on-failure
  - name: bridge                # Foxglove live view: ws://127.0.0.1:8765 (bridge.port)
    restart: on-failure
  # web: the console https://127.0.0.1:8443 and the phone page; it prints both with the
  # token and a QR code. --set web.host=0.0.0.0 opens it to the LAN (README: Web console).
  - name: web
    restart: on-failure
  # realtime: the control path (sim_robot, mapper, input) preempts cameras, logger and the
  # rest; with 3 or more CPUs it has the last one to itself (cpus: control / others).
  - name: sim_robot
    restart: on-failure
    realtime: {priority: 60, cpus: control}
  - name: camera_front          # one process per camera: each renders on its own core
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
  - name: input
    restart: on-failure
    realtime: {priority: 50, cpus: control}
    shutdown_on_exit: true      # Esc on the keyboard ends the session

logger:
  max_episodes: 0

monitor:
  log_interval_s: 10

sim_robot:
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
  mode: cartesian-delta         # cartesian-delta | diff-drive | joint-delta
  rate_hz: 30                   # least command rate (any: commands are velocities)
  pos_scale: 0.25               # m/s at full deflection; change live on mapper/params
  rot_scale: 1.0                # rad/s at full deflection
  smoothing: ema                # none | ema | moving-average
  smoothing_strength: 0.3
  deadman: {gamepad: true, spacemouse: true, phone: true}   # hold LB / the left button / the page's button

input:
  device: keyboard              # keyboard | terminal | gamepad | spacemouse | phone | scripted
  rate_hz: 30                   # least publish rate; device events go out at once
  gamepad: {path: auto, layout: xbox, deadzone: 0.1}
  scripted:
    episodes: 0
    wait_for: [robot/state, episode/status, camera/front, camera/wrist]
