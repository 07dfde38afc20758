"""The web bench's bare baseline server (bench/bare_web.py), without a browser."""

from __future__ import annotations

import json
import struct

import numpy as np

from teledemo.bench.bare_web import frame_payload
from teledemo.schemas import CameraFrame
from teledemo.schemas.codec import encode


def test_the_bare_server_relays_a_cameras_frame_as_its_jpeg_with_camera_seq_and_stamp():
    """The bare server reads CameraFrame's bytes with plain msgpack, not the schema: a
    change to the envelope must show here, not as a baseline page that draws nothing."""
    jpeg = b"\xff\xd8 a jpeg \xff\xd9"
    intrinsics = np.array([1.0, 1.0, 2.0, 1.5])
    frame = CameraFrame(camera="wrist", width=4, height=3, jpeg=jpeg, intrinsics=intrinsics)
    frame.seq, frame.stamp_ns, frame.src = 41, 1_700_000_000_123_456_789, "cameras"

    camera, payload = frame_payload(encode(frame))

    (head_length,) = struct.unpack_from("<I", payload)
    head = json.loads(payload[4 : 4 + head_length])
    assert camera == "wrist"
    assert head == {"camera": "wrist", "seq": 41, "stamp_ns": 1_700_000_000_123_456_789}
    assert payload[4 + head_length :] == jpeg
