"""One config module per process, named as the process (LeRobot's config_<name>.py pattern).

Each holds the dataclass its launch.yaml section builds (`CONFIG_CLASS`) and imports no
process: the launcher, the logger and the monitor build every process's config (and the
rates it publishes at) without loading MuJoCo, OpenCV or a device backend.
"""
