#!/usr/bin/env python3
"""`make bench-docker`: what the image costs here, measured from nothing.

Builds, under throw-away tags so the machine's cached images stay as they are:

1. the Debian bookworm + Python 3.11 base from Debian's packages (docker/base.sh, as
   `make docker-base`: mmdebstrap | docker import),
2. the wheelhouse on the host (docker/wheelhouse.sh: the host's pip, its HTTP cache included),
3. the image from docker/Dockerfile with --no-cache (every step timed), then once more with
   the cache (nothing changed: what a second `make docker-image` costs),

reads the sizes, runs a small `docker_train` training (2 worker containers) for the
time from `compose up` to the first training episode, and removes the throw-away images.

Writes <out>/docker.json and <out>/docker.md.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from snn_mh_launch import graph

REPO = Path(__file__).resolve().parents[1]
BASE_TAG, IMAGE_TAG = "snn-mh-base:bench", "snn-mh:bench"
WHEELS = "docker/wheels/bench-cp311"


def docker(*words: str) -> str:
    done = subprocess.run(["docker", *words], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"docker {' '.join(words[:2])}: {done.stderr.strip()[-500:]}")
    return done.stdout.strip()


def timed(cmd) -> float:
    """Seconds `cmd` took; RuntimeError with its last lines if it failed."""
    t0 = time.monotonic()
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {(done.stdout + done.stderr)[-1500:]}")
    return time.monotonic() - t0


def build(no_cache: bool) -> tuple[float, list[tuple[str, float]]]:
    """docker build of docker/Dockerfile on the bench base; (total s, [(step, s)])."""
    cmd = ["docker", "build", "--network", "none", "--build-arg", f"BASE={BASE_TAG}"]
    cmd += ["--build-arg", f"WHEELS={WHEELS}", "-f", "docker/Dockerfile", "-t", IMAGE_TAG, "."]
    if no_cache:
        cmd.insert(2, "--no-cache")
    env = dict(os.environ, DOCKER_BUILDKIT="0")  # the legacy builder prints its steps
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    steps, current, since, text = [], None, t0, []
    for line in proc.stdout:
        text.append(line)
        match = re.match(r"^Step \d+/\d+ : (.*)$", line.strip())
        if match:
            now = time.monotonic()
            if current:
                steps.append((current, now - since))
            current, since = match[1], now
    if proc.wait() != 0:
        raise RuntimeError("docker build failed:\n" + "".join(text)[-3000:])
    total = time.monotonic() - t0
    if current:
        steps.append((current, t0 + total - since))
    return total, steps


def first_training(out: Path) -> dict:
    """A small docker_train run: seconds from its start to the sampler's first episode."""
    exe = graph.resolve_executable("snn_mh_launch", "docker_train", os.environ)
    cmd = [str(exe), "--image", IMAGE_TAG]
    cmd += ["--out", str(out), "--workers", "2", "--episodes", "4", "--record", "1"]
    cmd += ["--sampler-param", "test_episodes:=2", "--sampler-param", "validation:=false"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    started, text = None, []
    for line in proc.stdout:
        text.append(line)
        if started is None and "training CartPole-v1 on plant" in line:
            started = time.monotonic() - t0
    total = time.monotonic() - t0
    if proc.wait() != 0 or started is None:
        raise RuntimeError("docker_train failed:\n" + "".join(text)[-3000:])
    return {"to_training_s": started, "total_s": total}


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="bench")
    ap.add_argument(
        "--report-only", action="store_true", help="rewrite <out>/docker.md from its docker.json"
    )
    args = ap.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        r = json.loads((out / "docker.json").read_text())
        (out / "docker.md").write_text(report(r) + "\n")
        return 0
    load = os.getloadavg()[0]
    info = json.loads(docker("info", "--format", "{{json .}}"))
    r = {
        "machine.cpus": os.cpu_count(),
        "machine.date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine.load_1min": load,
        "docker.server_version": info.get("ServerVersion"),
        "docker.storage_driver": info.get("Driver"),
        "docker.cgroup_version": info.get("CgroupVersion"),
    }
    try:
        print("[bench-docker] base image from Debian's packages ...", flush=True)
        r["base_build_s"] = timed(["docker/base.sh", BASE_TAG])
        print("[bench-docker] wheelhouse ...", flush=True)
        shutil.rmtree(REPO / WHEELS, ignore_errors=True)
        r["wheelhouse_s"] = timed(["docker/wheelhouse.sh", str(REPO / ".venv/bin/python"), WHEELS])
        files = [p for p in (REPO / WHEELS).iterdir() if p.is_file()]
        r["wheelhouse_files"] = len(files)
        r["wheelhouse_bytes"] = sum(p.stat().st_size for p in files)
        print("[bench-docker] image, no cache ...", flush=True)
        r["image_build_s"], steps = build(no_cache=True)
        r["image_build_steps"] = [{"step": s, "s": t} for s, t in steps if t >= 0.5]
        print("[bench-docker] image again, cached ...", flush=True)
        r["image_rebuild_cached_s"], _ = build(no_cache=False)
        r["base_bytes"] = int(docker("image", "inspect", BASE_TAG, "--format", "{{.Size}}"))
        r["image_bytes"] = int(docker("image", "inspect", IMAGE_TAG, "--format", "{{.Size}}"))
        venv = docker("run", "--rm", "--network", "none", IMAGE_TAG, "du", "-sb", "/opt/venv")
        r["venv_bytes"] = int(venv.split()[0])
        print("[bench-docker] a small training in containers ...", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            r["docker_train"] = first_training(Path(tmp) / "run")
    finally:
        subprocess.run(["docker", "rmi", "-f", IMAGE_TAG, BASE_TAG], capture_output=True)
        shutil.rmtree(REPO / WHEELS, ignore_errors=True)
    r["from_nothing_s"] = r["base_build_s"] + r["wheelhouse_s"] + r["image_build_s"]
    (out / "docker.json").write_text(json.dumps(r, indent=2) + "\n")
    (out / "docker.md").write_text(report(r) + "\n")
    print(report(r))
    return 0


def report(r: dict) -> str:
    mb = 1e6
    lines = [
        "# The image, measured here (`make bench-docker`, generated)",
        "",
        f"{r['machine.cpus']} CPUs, {r['machine.date']}, 1-min load {r['machine.load_1min']:.1f} "
        f"at the start (a shared machine); docker {r['docker.server_version']}, "
        f"{r['docker.storage_driver']}, cgroup v{r['docker.cgroup_version']}. Base "
        "snn-mh-base:bookworm (Debian bookworm + Python 3.11 from Debian's packages), no image "
        "registry.",
        "",
        "| step | time | size |",
        "|---|---|---|",
        f"| base image: mmdebstrap \\| docker import | {r['base_build_s']:.0f} s | "
        f"{r['base_bytes'] / mb:.0f} MB |",
        f"| wheelhouse on the host (pip's HTTP cache warm) | {r['wheelhouse_s']:.0f} s | "
        f"{r['wheelhouse_files']} files, {r['wheelhouse_bytes'] / mb:.0f} MB "
        "(a layer of the image too) |",
        f"| image, `docker build --no-cache` | {r['image_build_s']:.0f} s | "
        f"{r['image_bytes'] / mb:.0f} MB (the venv {r['venv_bytes'] / mb:.0f} MB) |",
        f"| **from nothing (the three above)** | **{r['from_nothing_s']:.0f} s** | |",
        f"| image again, nothing changed (cache) | {r['image_rebuild_cached_s']:.1f} s | |",
        "",
        "Image build steps of 0.5 s or more:",
        "",
        "| Dockerfile step | time |",
        "|---|---|",
    ]
    for s in r["image_build_steps"]:
        step = s["step"].replace("|", "\\|")
        lines.append(f"| `{step[:90]}{'…' if len(step) > 90 else ''}` | {s['s']:.1f} s |")
    t = r["docker_train"]
    lines += [
        "",
        f"A training in containers (`docker_train`, recorder + 2 worker containers + "
        f"sampler, 4 episodes): {t['to_training_s']:.0f} s from the start to the first training "
        f"episode (compose up, the nodes' start, the recorder matching every worker), "
        f"{t['total_s']:.0f} s in all.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
