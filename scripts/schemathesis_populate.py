#!/usr/bin/env python3
"""Populates a fresh posetrack server through its API, for the Schemathesis run (scripts/schemathesis).

Usage: schemathesis_populate.py --url http://127.0.0.1:PORT --token ADMIN_TOKEN --data DIR
           [--dictionaries OUT.toml]

Creates, through the HTTP API and the gateway WebSocket:
  - subject "main": sessions from BVH trials of DIR/cmu/subject16_snu_retargeted_30fps (noise=mems,
    seed=0), a model trained on them (polls the job until done), an evaluation of it, and a short
    closed stream (so /position, /positions and /track have data);
  - subject "spare": one session and no model; the DELETE operations get its ids (see
    scripts/schemathesis.toml), so that deleting cannot take away the main subject's data;
  - one token of each role (analyst, operator, gateway; the admin token is the server's first),
    the gateway one bound to the main subject.

Prints one JSON object with every id (and the tokens) on stdout. With --dictionaries it also writes
Schemathesis `[dictionaries.*]` tables of these ids (appended to scripts/schemathesis.toml by
scripts/schemathesis). Standard library only, plus `websockets` (pinned in
scripts/schemathesis-requirements.txt). Exits non-zero on any unexpected answer.
"""

import argparse
import asyncio
import json
import os
import sys
import time
import urllib.error
import urllib.request
import uuid

import websockets

TRIALS_DIR = "cmu/subject16_snu_retargeted_30fps"
MAIN_TRIALS = ["16_01.bvh", "16_02.bvh", "16_05.bvh"]
SPARE_TRIALS = ["16_03.bvh"]
# At most this many frames of the first session are streamed (16_01 has 80).
STREAM_FRAMES = 120


def log(msg):
    print(f"populate: {msg}", file=sys.stderr, flush=True)


class Api:
    def __init__(self, url, token):
        self.url = url.rstrip("/")
        self.token = token

    def call(self, method, path, body=None, content_type=None, expect=(200,), raw=False):
        data = None
        headers = {"Authorization": f"Bearer {self.token}"}
        if body is not None:
            if content_type is None:
                data = json.dumps(body).encode()
                headers["Content-Type"] = "application/json"
            else:
                data = body
                headers["Content-Type"] = content_type
        req = urllib.request.Request(self.url + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=300) as r:
                status, payload = r.status, r.read()
        except urllib.error.HTTPError as e:
            status, payload = e.code, e.read()
        if status not in expect:
            raise SystemExit(
                f"populate: {method} {path}: expected {expect}, got {status}: {payload[:500]!r}"
            )
        if raw:
            return payload
        return json.loads(payload) if payload else None


def multipart(fields, files):
    """fields: [(name, text)]; files: [(name, filename, bytes)] -> (body, content type)."""
    boundary = "posetrack-" + uuid.uuid4().hex
    out = bytearray()
    for name, text in fields:
        out += f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'.encode()
        out += text.encode() + b"\r\n"
    for name, filename, content in files:
        out += (
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        out += content + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out), f"multipart/form-data; boundary={boundary}"


def upload(api, subject_id, data_dir, trials):
    files = []
    for t in trials:
        with open(os.path.join(data_dir, TRIALS_DIR, t), "rb") as f:
            files.append(("file", t, f.read()))
    body, ctype = multipart([("noise", "mems"), ("seed", "0")], files)
    created = api.call(
        "POST", f"/api/v1/subjects/{subject_id}/sessions", body, ctype, expect=(201,)
    )
    return [s["id"] for s in created["sessions"]]


def train(api, subject_id, session_ids):
    job = api.call(
        "POST",
        f"/api/v1/subjects/{subject_id}/models",
        {"session_ids": session_ids},
        expect=(202,),
    )
    deadline = time.monotonic() + 600
    while True:
        job = api.call("GET", f"/api/v1/jobs/{job['id']}")
        if job["status"] == "done":
            return job
        if job["status"] == "failed":
            raise SystemExit(f"populate: training failed: {job.get('error')}")
        if time.monotonic() > deadline:
            raise SystemExit(f"populate: training not done after 600 s: {job}")
        time.sleep(0.5)


async def stream(ws_url, token, subject_id, frames):
    """Opens a gateway stream, sends the frames' orientations as samples, closes it."""
    async with websockets.connect(f"{ws_url}/api/v1/ws/gateway?token={token}") as ws:
        await ws.send(json.dumps({"type": "open", "subject_id": subject_id}))
        opened = json.loads(await asyncio.wait_for(ws.recv(), 30))
        if opened.get("type") != "opened":
            raise SystemExit(f"populate: expected opened, got {opened}")
        devices = opened["devices"]
        if len(devices) != len(frames[0]["orientations"]):
            raise SystemExit(
                f"populate: the model has {len(devices)} devices, the session frames "
                f"{len(frames[0]['orientations'])}"
            )
        estimates = 0
        for i, fr in enumerate(frames):
            msg = {"type": "sample", "t": fr["t"], "orientations": fr["orientations"]}
            if fr.get("heading") is not None:
                msg["heading"] = fr["heading"]
            await ws.send(json.dumps(msg))
            reply = json.loads(await asyncio.wait_for(ws.recv(), 30))
            if reply.get("type") != "estimate":
                raise SystemExit(f"populate: sample {i}: expected an estimate, got {reply}")
            estimates += 1
        await ws.send(json.dumps({"type": "close"}))
        closed = json.loads(await asyncio.wait_for(ws.recv(), 30))
        if closed.get("type") != "closed":
            raise SystemExit(f"populate: expected closed, got {closed}")
        return opened["stream_id"], estimates


def toml_dictionaries(ids):
    lines = [
        "",
        "# --- Written by scripts/schemathesis_populate.py for this run: the populated ids. ---",
    ]

    def table(name, values):
        lines.append(f"[dictionaries.{name}]")
        lines.append("values = [" + ", ".join(json.dumps(v) for v in values) + "]")

    table("subject_id", [ids["subject_id"]])
    table("session_id", ids["session_ids"])
    table("model_version", [ids["model_version"]])
    table("job_id", [ids["job_id"]])
    table("evaluation_id", [ids["evaluation_id"]])
    table("stream_id", [ids["stream_id"]])
    table("spare_subject_id", [ids["spare_subject_id"]])
    table("spare_session_id", ids["spare_session_ids"])
    table("frames_format", ["json", "csv"])
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True, help="http://HOST:PORT")
    ap.add_argument("--token", required=True, help="an admin token")
    ap.add_argument("--data", required=True, help="the recordings directory (shared/data)")
    ap.add_argument("--dictionaries", help="write Schemathesis dictionary tables here")
    args = ap.parse_args()
    api = Api(args.url, args.token)
    t0 = time.monotonic()

    subject = api.call("POST", "/api/v1/subjects", {"name": "schemathesis main"}, expect=(201,))
    sid = subject["id"]
    session_ids = upload(api, sid, args.data, MAIN_TRIALS)
    log(f"subject {sid}: sessions {session_ids}")
    job = train(api, sid, session_ids)
    version = job["model_version"]
    log(f"subject {sid}: model version {version} (job {job['id']})")
    evaluation = api.call(
        "POST",
        "/api/v1/evaluations",
        {"subject_id": sid, "session_ids": session_ids[:1], "max_points": 50},
        expect=(201,),
    )
    log(f"evaluation {evaluation['id']}")

    tokens = {"admin": args.token}
    for role in ("analyst", "operator", "gateway"):
        body = {"role": role, "label": f"schemathesis {role}"}
        if role == "gateway":
            body["subjects"] = [sid]
        created = api.call("POST", "/api/v1/tokens", body, expect=(201,))
        tokens[role] = created["token"]

    frames_doc = api.call(
        "GET", f"/api/v1/subjects/{sid}/sessions/{session_ids[0]}/frames?format=json"
    )
    frames = frames_doc["frames"][:STREAM_FRAMES]
    ws_url = "ws" + args.url[len("http"):] if args.url.startswith("http") else args.url
    stream_id, estimates = asyncio.run(stream(ws_url, tokens["gateway"], sid, frames))
    log(f"stream {stream_id}: {estimates} estimates")
    position = api.call("GET", f"/api/v1/subjects/{sid}/position")
    track = api.call("GET", f"/api/v1/subjects/{sid}/track?stream_id={stream_id}")
    if not track.get("points"):
        raise SystemExit(f"populate: the stream's track is empty: {track}")

    spare = api.call("POST", "/api/v1/subjects", {"name": "schemathesis spare"}, expect=(201,))
    spare_sessions = upload(api, spare["id"], args.data, SPARE_TRIALS)
    log(f"spare subject {spare['id']}: sessions {spare_sessions}")

    ids = {
        "subject_id": sid,
        "session_ids": session_ids,
        "model_version": version,
        "job_id": job["id"],
        "evaluation_id": evaluation["id"],
        "stream_id": stream_id,
        "stream_estimates": estimates,
        "position": position,
        "spare_subject_id": spare["id"],
        "spare_session_ids": spare_sessions,
        "tokens": tokens,
    }
    if args.dictionaries:
        with open(args.dictionaries, "w") as f:
            f.write(toml_dictionaries(ids))
    log(f"done in {time.monotonic() - t0:.1f} s")
    print(json.dumps(ids, indent=1))


if __name__ == "__main__":
    main()
