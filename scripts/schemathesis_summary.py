#!/usr/bin/env python3
"""Groups the failures in a Schemathesis NDJSON report (target/schemathesis/report.ndjson).

Usage: scripts/schemathesis_summary.py [target/schemathesis/report.ndjson]

One group per check, operation, response status, content type and response message (numbers and
`quoted` values folded), with the number of failing cases, the phases, and the shortest case as a
curl command ($TOKEN for the bearer token). Standard library only.
"""

import base64
import collections
import json
import re
import shlex
import sys

SKIP_HEADERS = {"user-agent", "accept", "accept-encoding", "connection", "content-length",
                "x-schemathesis-testcaseid"}


def decode(blob):
    if not blob:
        return ""
    return base64.b64decode(blob["$base64"]).decode("utf-8", "replace")


def fold(text):
    text = re.sub(r"\b(subject|session) -?\d+", r"\1 N", text)
    text = re.sub(r"\d{3,}", "N", text)
    return re.sub(r"`[^`]*`", "`X`", text)[:140]


def printable(text):
    return re.sub(r"[\x00-\x08\x0b-\x1f\x7f]", lambda m: f"\\x{ord(m.group()):02x}", text)


def main():
    path = sys.argv[1] if len(sys.argv) > 1 else "target/schemathesis/report.ndjson"
    groups = collections.OrderedDict()
    for line in open(path):
        event = json.loads(line)
        if "ScenarioFinished" not in event:
            continue
        finished = event["ScenarioFinished"]
        recorder = finished["recorder"]
        for case_id, checks in recorder.get("checks", {}).items():
            for check in checks:
                if check["status"] == "success":
                    continue
                failure = check.get("failure_info", {}).get("failure", {})
                interaction = recorder.get("interactions", {}).get(case_id)
                if not interaction or not interaction.get("response"):
                    continue
                request, response = interaction["request"], interaction["response"]
                body = decode(response.get("content"))
                ctype = (response["headers"].get("content-type") or [""])[0]
                key = (check["name"], failure.get("code"), failure.get("operation") or recorder["label"],
                       response["status_code"], ctype, fold(body))
                group = groups.setdefault(key, {"n": 0, "phases": set(), "case": None,
                                                "message": failure.get("message", "")})
                group["n"] += 1
                group["phases"].add(finished["phase"])
                request_body = decode(request.get("body")) or None
                size = len(request["uri"]) + len(request_body or "")
                if group["case"] is None or size < group["case"][0]:
                    headers = {k: v[0] for k, v in request["headers"].items() if k.lower() not in SKIP_HEADERS}
                    group["case"] = (size, request["method"], request["uri"], request_body, headers, body)
    print(f"{len(groups)} groups, {sum(g['n'] for g in groups.values())} failing checks")
    for (check, code, operation, status, ctype, _), group in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][2])):
        _, method, uri, request_body, headers, body = group["case"]
        hdrs = " ".join("-H " + shlex.quote(f"{k}: {re.sub(r'pt_[0-9a-f]+', '$TOKEN', v)}") for k, v in headers.items())
        data = f" --data-binary {shlex.quote(request_body[:400])}" if request_body else ""
        print(f"\n== {check} {code} | {operation} | {status} {ctype} | {group['n']} cases {sorted(group['phases'])}")
        print("   " + group["message"].replace("\n", " / ")[:300])
        print(printable(f"   curl -sS -X {method} {hdrs}{data} {shlex.quote(uri[:400])}"))
        print(printable(f"   -> {body[:300]}"))


if __name__ == "__main__":
    main()
