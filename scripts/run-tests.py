#!/usr/bin/env python3
"""Runs the workspace's test binaries several at a time, as `cargo test` would run them one after another.

Why: most end-to-end tests wait on the simulator's paced clock, not on the CPU (a whole binary uses about half
a core), so `cargo test`, which runs one binary at a time, leaves the machine mostly idle. Each binary still
runs its own tests on `--test-threads` threads as under cargo.

Usage: scripts/run-tests.py [--jobs N] [--alone NAME,...] [CARGO TEST ARGS...] [-- TEST BINARY ARGS...]
  --alone: test binaries (by name, e.g. `iio`) run after the others, one at a time.
  The cargo arguments select what to build (default `--release --workspace`); the binary arguments go to every
  test binary, as after `cargo test ... --`. Each binary's output is printed whole when it ends, the slowest
  binaries of the last run start first (their times are kept in target/test-times.json), and the exit status
  is non-zero when any binary failed, naming each.
"""

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed


def main(argv):
    jobs = int(os.environ.get("RATECTL_TEST_JOBS", "3"))
    alone = set()
    while argv[:1] in (["--jobs"], ["--alone"]):
        if len(argv) < 2:
            sys.exit(f"run-tests: {argv[0]} takes a value")
        if argv[0] == "--jobs":
            if not argv[1].isdigit() or int(argv[1]) < 1:
                sys.exit("run-tests: --jobs takes a whole number of at least 1")
            jobs = int(argv[1])
        else:
            alone |= set(argv[1].split(","))
        argv = argv[2:]
    cargo_args, bin_args = argv, []
    if "--" in argv:
        i = argv.index("--")
        cargo_args, bin_args = argv[:i], argv[i + 1 :]
    cargo_args = cargo_args or ["--release", "--workspace"]

    # Build, and learn each test binary and the package it belongs to (cargo runs a binary in its package's folder).
    build = subprocess.run(
        ["cargo", "test", *cargo_args, "--no-run", "--message-format=json-render-diagnostics"],
        stdout=subprocess.PIPE,
        text=True,
    )
    if build.returncode != 0:
        sys.exit(f"run-tests: `cargo test {' '.join(cargo_args)} --no-run` failed (status {build.returncode})")
    binaries = []
    for line in build.stdout.splitlines():
        msg = json.loads(line)
        if msg.get("reason") == "compiler-artifact" and msg.get("executable") and msg["profile"]["test"]:
            name = msg["target"]["name"]
            kind = msg["target"]["kind"][0]
            src = msg["target"]["src_path"]
            binaries.append((f"{name} ({kind}, {os.path.relpath(src)})", msg["executable"], os.path.dirname(msg["manifest_path"])))
    if not binaries:
        sys.exit("run-tests: cargo built no test binary")
    target_dir = json.loads(
        subprocess.run(["cargo", "metadata", "--format-version=1", "--no-deps"], stdout=subprocess.PIPE, check=True, text=True).stdout
    )["target_directory"]
    times_path = os.path.join(target_dir, "test-times.json")
    try:
        with open(times_path) as f:
            last = json.load(f)
    except (OSError, ValueError):
        last = {}
    # Longest first: the run then ends close to when its longest binary does.
    binaries.sort(key=lambda b: -last.get(b[0], 0.0))

    def run(entry):
        label, exe, cwd = entry
        t0 = time.monotonic()
        p = subprocess.run([exe, *bin_args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, errors="replace")
        return label, p.returncode, p.stdout, time.monotonic() - t0

    failed, times = [], {}
    t_start = time.monotonic()

    def report(result):
        label, rc, out, secs = result
        times[label] = secs
        status = "ok" if rc == 0 else f"FAILED (status {rc})"
        sys.stdout.write(f"\n     Running {label}: {status} in {secs:.1f} s\n{out}")
        sys.stdout.flush()
        if rc != 0:
            failed.append(label)

    by_name = lambda b: b[0].split(" ")[0] in alone
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for fut in as_completed([pool.submit(run, b) for b in binaries if not by_name(b)]):
            report(fut.result())
    # The binaries named by --alone, one at a time on an otherwise idle machine.
    for b in binaries:
        if by_name(b):
            report(run(b))
    with open(times_path, "w") as f:
        json.dump({**last, **times}, f, indent=1, sort_keys=True)
    print(f"\nrun-tests: {len(binaries)} test binaries, {jobs} at a time, in {time.monotonic() - t_start:.0f} s")
    if failed:
        print("run-tests: failed:\n  " + "\n  ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
