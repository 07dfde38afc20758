"""A camera LeRobot's own OpenCVCamera can open with no hardware, for `bench leader-follower`.

    python -m teledemo.bench.paced_camera FIFO VIDEO FPS

It writes every frame of VIDEO as a JPEG into the named pipe FIFO, FPS frames a second,
looping, until the reader closes the pipe. LeRobot's OpenCVCamera cannot play a video file
as a camera: it refuses to set the size or rate of one, and without them its read thread
decodes the file as fast as it can and stops at its end. On a pipe fed at a camera's pace,
its read blocks until the next frame arrives, as it does on a USB camera, and the same
frames reach LeRobot's loop at the rate our rig's cameras read them from the file.
"""

from __future__ import annotations

import sys
import time


def jpeg_frames(video: str) -> list[bytes]:
    """Every frame of the video, JPEG-encoded as a camera sends MJPG."""
    import cv2

    capture = cv2.VideoCapture(video)
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(cv2.imencode(".jpg", image)[1].tobytes())
    capture.release()
    if not frames:
        raise SystemExit(f"paced_camera: no frame in {video}")
    return frames


def feed(fifo: str, frames: list[bytes], fps: float) -> None:
    """Write the frames into the pipe at `fps`, looping, until its reader goes away."""
    with open(fifo, "wb", buffering=0) as out:  # blocks until the camera opens the pipe
        next_t = time.monotonic()
        i = 0
        while True:
            try:
                out.write(frames[i % len(frames)])
            except BrokenPipeError:
                return
            i += 1
            next_t += 1.0 / fps
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)


def main() -> None:
    fifo, video, fps = sys.argv[1:]
    feed(fifo, jpeg_frames(video), float(fps))


if __name__ == "__main__":
    main()
