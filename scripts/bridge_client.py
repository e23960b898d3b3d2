#!/usr/bin/env python3
"""A robot-side client of the AllDayNav bridge (`alldaynav serve`), standard library only.

Replays recorded camera frames through a bridge server and prints the waypoints it answers:
a folder of JPEG files (in name order), or an MCAP file's compressed images when the `mcap`
package is installed (`pip install mcap`). The protocol is docs/bridge/README.md.

    ALLDAYNAV_BRIDGE_TOKEN=... scripts/bridge_client.py --url http://127.0.0.1:8765 \
        --frames-dir out/frames --instruction "go to the sofa" --hz 5

Exit status 0 when every frame was answered; the answers go to stdout as JSON lines.
"""

import argparse
import base64
import json
import os
import pathlib
import sys
import time
import urllib.error
import urllib.request


class BridgeError(Exception):
    def __init__(self, status, message):
        super().__init__(f"bridge server answered {status}: {message}")
        self.status = status


class Bridge:
    def __init__(self, url, token):
        self.url = url.rstrip("/")
        self.token = token

    def call(self, method, path, body=None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=60) as res:
                raw = res.read()
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                message = json.loads(raw)["error"]
            except (ValueError, KeyError):
                message = raw.decode(errors="replace")
            raise BridgeError(e.code, message) from None
        return json.loads(raw) if raw else None

    def open(self, robot_id):
        return self.call("POST", "/v1/sessions", {"robot_id": robot_id})

    def instruction(self, session, text):
        return self.call("POST", f"/v1/sessions/{session}/instruction", {"text": text})

    def frame(self, session, jpeg, t_micros, odometry=None, collision=False):
        body = {
            "t_micros": t_micros,
            "jpeg_b64": base64.b64encode(jpeg).decode(),
            "odometry": odometry,
            "collision": collision,
        }
        return self.call("POST", f"/v1/sessions/{session}/frames", body)

    def end(self, session, reason):
        return self.call("POST", f"/v1/sessions/{session}/end", {"reason": reason})

    def close(self, session):
        return self.call("DELETE", f"/v1/sessions/{session}")


def folder_frames(folder):
    files = sorted(p for p in pathlib.Path(folder).iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
    if not files:
        sys.exit(f"error: no .jpg files in {folder}")
    for i, p in enumerate(files):
        yield p.read_bytes(), i * 200_000


def mcap_frames(path, topic):
    try:
        from mcap.reader import make_reader
    except ImportError:
        sys.exit("error: reading MCAP needs the mcap package: pip install mcap")
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=[topic] if topic else None):
            data = message.data
            # A CompressedImage carries its JPEG after the header; find the JPEG start of image.
            start = data.find(b"\xff\xd8")
            if start >= 0:
                yield data[start:], message.log_time // 1000


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8765")
    ap.add_argument("--token-file", help="file with the bearer token (else ALLDAYNAV_BRIDGE_TOKEN)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--frames-dir", help="a folder of JPEG frames")
    src.add_argument("--mcap", help="an MCAP file with compressed images")
    ap.add_argument("--topic", help="the MCAP image topic (default: every topic)")
    ap.add_argument("--instruction", help="default: the server's own self-instructions")
    ap.add_argument("--robot", default="py-robot")
    ap.add_argument("--hz", type=float, help="frames per second (default: as fast as answers come)")
    args = ap.parse_args()

    if args.token_file:
        token = pathlib.Path(args.token_file).read_text().strip()
    else:
        token = os.environ.get("ALLDAYNAV_BRIDGE_TOKEN", "").strip()
    if not token:
        sys.exit("error: no bearer token: set ALLDAYNAV_BRIDGE_TOKEN or give --token-file")

    bridge = Bridge(args.url, token)
    frames = folder_frames(args.frames_dir) if args.frames_dir else mcap_frames(args.mcap, args.topic)
    session = bridge.open(args.robot)["session_id"]
    in_episode = False
    answered = 0
    try:
        for jpeg, t in frames:
            if not in_episode:
                goal = bridge.instruction(session, args.instruction)
                print(json.dumps({"goal": goal}), flush=True)
                in_episode = True
            sent = time.monotonic()
            reply = bridge.frame(session, jpeg, t)
            answered += 1
            print(json.dumps({"waypoints": reply}), flush=True)
            in_episode = not reply["episode_done"]
            if args.hz:
                time.sleep(max(0.0, 1.0 / args.hz - (time.monotonic() - sent)))
        if in_episode:
            print(json.dumps({"ended": bridge.end(session, "end of the recording")}), flush=True)
    except BridgeError as e:
        sys.exit(f"error: {e}")
    finally:
        try:
            bridge.close(session)
        except BridgeError:
            pass
    print(f"{answered} frames answered", file=sys.stderr)


if __name__ == "__main__":
    main()
