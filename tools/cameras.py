"""teledemo cameras list: the video devices this machine has, for `source:` in launch.yaml.

Lists /dev/video* with the kernel's name for each and, with --probe, what OpenCV gets when
it opens them (resolution and fps). Capture-less nodes (metadata nodes of UVC cameras)
show as not openable.
"""

from __future__ import annotations

import argparse
import glob
import json
import os


def list_cameras(probe: bool) -> list[dict]:
    found = []
    for path in sorted(glob.glob("/dev/video*"), key=lambda p: (len(p), p)):
        node = os.path.basename(path)
        try:
            with open(f"/sys/class/video4linux/{node}/name") as f:
                name = f.read().strip()
        except OSError:
            name = ""
        entry = {"source": path, "name": name, "readable": os.access(path, os.R_OK)}
        if probe and entry["readable"]:
            import cv2

            cap = cv2.VideoCapture(path)
            entry["opens"] = cap.isOpened()
            if cap.isOpened():
                entry["width"] = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
                entry["height"] = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
                entry["fps"] = cap.get(cv2.CAP_PROP_FPS)
            cap.release()
        found.append(entry)
    return found


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="cameras_command", required=True, metavar="ACTION")
    ls = sub.add_parser("list", help="list the video devices of this machine")
    ls.add_argument("--probe", action="store_true", help="open each one to read its mode")
    ls.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    cams = list_cameras(args.probe)
    if args.json:
        print(json.dumps(cams, indent=2))
        return 0
    if not cams:
        print("no cameras found (looked at /dev/video*). A video file or an rtsp:// or "
              "http:// URL also works as a camera source.")  # fmt: skip
        return 0
    for cam in cams:
        mode = ""
        if "opens" in cam:
            mode = (f"  {cam['width']}x{cam['height']} @ {cam['fps']:g} fps" if cam["opens"]
                    else "  (does not open: a metadata node?)")  # fmt: skip
        access = "" if cam["readable"] else "  (not readable: add yourself to the video group)"
        print(f"{cam['source']:<14} {cam['name']}{mode}{access}")
    return 0
