"""Times file to result: `ratectl allan --csv F --rate-hz R --taus octave --json` against pandas.read_csv
plus allantools.oadev on the six channels of the same file, and compares the deviations.

The data are bench_allan.py's (white noise, a Gauss-Markov bias and an offset per channel, as the simulated
thesis IMU at 1 kHz), written as ratectl's CSV. Each side is timed end to end from the file (the page
cache is warm for both: the file is read once before either is timed). Prints a table and one JSON line."""
import argparse
import json
import os
import subprocess
import tempfile
import time

import allantools
import numpy as np
import pandas as pd

from bench_allan import make_data

CHANNELS = ["gx_dps", "gy_dps", "gz_dps", "ax_g", "ay_g", "az_g"]


def write_csv(path, data, rate):
    n = data.shape[1]
    frame = pd.DataFrame({"t_s": np.arange(n) / rate, "step": np.zeros(n, dtype=np.int64)})
    for c, name in enumerate(CHANNELS):
        frame[name] = data[c]
    frame.to_csv(path, index=False, float_format="%.9g")


def best_of(k, f):
    best, out = None, None
    for _ in range(k):
        t0 = time.perf_counter()
        out = f()
        dt = time.perf_counter() - t0
        best = dt if best is None else min(best, dt)
    return best, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=2_000_000)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--ratectl", required=True)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "imu.csv")
        write_csv(path, make_data(a.rows, 6, a.rate), a.rate)
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            while f.read(1 << 24):
                pass

        def python_side():
            frame = pd.read_csv(path)
            return [allantools.oadev(frame[c].to_numpy(), rate=a.rate, data_type="freq", taus="octave")
                    for c in CHANNELS]

        def ratectl_side():
            cmd = [a.ratectl, "allan", "--csv", path, "--rate-hz", str(a.rate), "--taus", "octave", "--json"]
            return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)

        t_py, ref = best_of(a.repeat, python_side)
        t_rc, ours = best_of(a.repeat, ratectl_side)
    max_rel = 0.0
    for (taus, devs, *_), name in zip(ref, CHANNELS):
        ch = ours["channels"][name.split("_")[0]]
        if len(ch["adev"]) != len(devs) or not np.allclose(ch["tau_s"], taus, rtol=0, atol=1e-12):
            raise SystemExit(f"{name}: τ lists differ: {ch['tau_s']} vs {list(taus)}")
        max_rel = max(max_rel, float(np.max(np.abs(np.array(ch["adev"]) - devs) / devs)))
    summary = {
        "rows": a.rows,
        "csv_bytes": size,
        "pandas_allantools_s": t_py,
        "ratectl_s": t_rc,
        "speedup": t_py / t_rc,
        "ratectl_mb_per_s": size / t_rc / 1e6,
        "max_relative_difference": max_rel,
    }
    print(f"allan from a {size / 1e6:.0f} MB CSV ({a.rows} rows × 6 channels), octave τ, best of {a.repeat}")
    print(f"  pandas read_csv + allantools oadev  {t_py:7.2f} s")
    print(f"  ratectl allan --csv                 {t_rc:7.2f} s   ({summary['ratectl_mb_per_s']:.0f} MB/s)")
    print(f"  speed-up                            {summary['speedup']:7.2f} ×")
    print(f"  largest relative difference of the deviations: {max_rel:.2e}")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
