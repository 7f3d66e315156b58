#!/usr/bin/env python3
"""Writes the seed inputs of the fuzz targets from the shared data ($POSETRACK_DATA, default
../shared/data beside the repository) into fuzz/corpus/<target>/seed-*.

Seeds are small excerpts, never whole data files: a BVH's hierarchy with its first frames (and
`Frames:` set to match), an ASF reduced to the leg bones, an AMC's first frames. The session
seeds are made from the BVH seeds by `posetrack import` (pass the binary as the first argument).
Run by `scripts/fuzz seeds`; the output is committed, so this is needed only to change them.
"""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(os.environ.get("POSETRACK_DATA", ROOT.parent / "shared" / "data"))
CORPUS = ROOT / "fuzz" / "corpus"
FRAMES = 12


def out(target, name, text):
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / f"seed-{name}").write_text(text)


def bvh_excerpt(path, frames=FRAMES):
    lines = path.read_text().splitlines(keepends=True)
    motion = next(i for i, l in enumerate(lines) if l.strip().upper() == "MOTION")
    head = lines[: motion + 1]
    rest = lines[motion + 1 :]
    frame_time = next(l for l in rest if l.strip().lower().startswith("frame time"))
    data = [l for l in rest if l.strip() and not l.strip().lower().startswith("frame")]
    return "".join(head) + f"Frames: {frames}\n" + frame_time + "".join(data[:frames])


LEG_BONES = {"lhipjoint", "lfemur", "ltibia", "lfoot", "ltoes",
             "rhipjoint", "rfemur", "rtibia", "rfoot", "rtoes"}


def asf_legs(path):
    """The ASF with only the leg bones (and their hierarchy lines), without :documentation."""
    text = path.read_text()
    head, rest = text.split(":bonedata", 1)
    bonedata, hierarchy = rest.split(":hierarchy", 1)
    blocks = bonedata.split("begin")[1:]
    kept = []
    for b in blocks:
        name = next(l.split()[1] for l in b.splitlines() if l.strip().startswith("name"))
        if name in LEG_BONES:
            kept.append("  begin" + b.rstrip() + "\n")
    hier = []
    for l in hierarchy.splitlines():
        t = l.split()
        if t and t[0] not in ("begin", "end"):
            kids = [k for k in t[1:] if k in LEG_BONES]
            if (t[0] == "root" or t[0] in LEG_BONES) and kids:
                hier.append("    " + " ".join([t[0]] + kids))
    head = head.split(":documentation")[0] + head.split(":root", 1)[1].join([":root", ""]) \
        if ":documentation" in head else head
    return head + ":bonedata\n" + "".join(kept) + ":hierarchy\n  begin\n" + "\n".join(hier) + "\n  end\n"


def amc_excerpt(path, frames=FRAMES):
    lines = path.read_text().splitlines(keepends=True)
    out_lines, seen = [], 0
    for l in lines:
        if l.strip().isdigit():
            seen += 1
            if seen > frames:
                break
        out_lines.append(l)
    return "".join(out_lines)


def main():
    bvhs = {
        "cmu-16_15": DATA / "cmu/subject16_original/16_15.bvh",
        "snu-16_01": DATA / "cmu/subject16_snu_retargeted_30fps/16_01.bvh",
        "snu-walk": DATA / "snu_long_walks_30fps/walk_normal_left_45.bvh",
    }
    for name, p in bvhs.items():
        out("bvh", name, bvh_excerpt(p))
    out("asf", "16-legs", asf_legs(DATA / "cmu/subject16_original/16.asf"))
    out("asf", "35-prefix", (DATA / "cmu/subject35_original/35.asf").read_text()[:3000])
    out("amc", "16_15", amc_excerpt(DATA / "cmu/subject16_original/16_15.amc"))
    out("amc", "35_01", amc_excerpt(DATA / "cmu/subject35_original/35_01.amc", 4))
    if len(sys.argv) > 1:
        exe = sys.argv[1]
        tmp = CORPUS / ".tmp"
        tmp.mkdir(exist_ok=True)
        for name in ("cmu-16_15", "snu-16_01"):
            src = tmp / f"{name}.bvh"
            src.write_text(bvh_excerpt(bvhs[name]))
            for form, ext, extra in (("quat", "json", []), ("euler-mems", "csv",
                                     ["--euler", "--noise", "mems", "--seed", "3"]),
                                     ("quat", "csv", []), ("euler-mems", "json",
                                     ["--euler", "--noise", "mems", "--seed", "3"])):
                dst = tmp / f"{name}-{form}.{ext}"
                subprocess.run([exe, "import", str(src), "--to", str(dst)] + extra, check=True)
                out(f"session_{ext}", f"{name}-{form}", dst.read_text())
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()


main()
