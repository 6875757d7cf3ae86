"""Times allantools.oadev and `ratectl bench allan` on the same seeded data and compares their results.

The data: per channel white noise plus a Gauss-Markov bias and an offset (the accelerometer z channel sits
at 1 g), like the simulated thesis IMU at 1 kHz. Both tools get the data in memory; file reading is not
timed. Prints a table and one JSON line with the figures."""
import argparse
import json
import os
import resource
import shutil
import subprocess
import tempfile
import time

import allantools
import numpy as np


def make_data(n, channels, rate):
    rng = np.random.default_rng(20261214)
    out = np.empty((channels, n))
    for c in range(channels):
        gyro = c < 3
        white = (0.0015 if gyro else 0.00027) * np.sqrt(rate)
        gm_sigma, gm_tau = (0.005, 15.0) if gyro else (0.5e-3, 1.0)
        phi = np.exp(-1.0 / (rate * gm_tau))
        drive = rng.standard_normal(n) * gm_sigma * np.sqrt(1 - phi * phi)
        # A first-order recursion in blocks with numpy: x_k = phi x_{k-1} + w_k.
        gm = np.empty(n)
        x = gm_sigma * rng.standard_normal()
        block = 1 << 16
        powers = phi ** np.arange(1, block + 1)
        for s in range(0, n, block):
            w = drive[s:s + block]
            k = len(w)
            # y_j = phi^(j+1) x + sum_{i<=j} phi^(j-i) w_i, via a scaled cumulative sum.
            scaled = np.cumsum(w / powers[:k]) * powers[:k]
            gm[s:s + k] = powers[:k] * x + scaled
            x = gm[s + k - 1]
        offset = [1.1, 1.1, 1.7, 0.35, 0.35, 1.25][c % 6]
        out[c] = offset + gm + white * rng.standard_normal(n)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=10_000_000)
    ap.add_argument("--channels", type=int, default=6)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--ratectl", required=True)
    a = ap.parse_args()

    data = make_data(a.samples, a.channels, a.rate)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "data.f64")
        data.astype("<f8").tofile(path)
        t0 = time.perf_counter()
        ref = [allantools.oadev(data[c], rate=a.rate, data_type="freq", taus="octave") for c in range(a.channels)]
        t_allantools = time.perf_counter() - t0
        py_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        cmd = [a.ratectl, "bench", "allan", "--input", path, "--channels", str(a.channels), "--rate-hz", str(a.rate)]
        r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        # The same on one core (allantools uses one): taskset pins it, available_parallelism follows.
        one = None
        if shutil.which("taskset"):
            one = json.loads(subprocess.run(["taskset", "-c", "0"] + cmd, check=True, capture_output=True,
                                            text=True).stdout)
        # The other deviations against allantools on a shorter prefix (correctness, not timed).
        prefix = os.path.join(d, "prefix.f64")
        short = data[:, :100_000].copy()
        short.astype("<f8").tofile(prefix)
        other_rel = {}
        for kind in ["adev", "mdev", "hdev", "ohdev"]:
            o = json.loads(subprocess.run([a.ratectl, "bench", "allan", "--input", prefix, "--channels",
                                           str(a.channels), "--rate-hz", str(a.rate), "--kind", kind, "--repeat", "1"],
                                          check=True, capture_output=True, text=True).stdout)
            worst = 0.0
            for c in range(a.channels):
                t, dev = getattr(allantools, kind)(short[c], rate=a.rate, data_type="freq", taus="octave")[:2]
                ours = np.array(o["adev"][c])
                if len(ours) != len(dev) or not np.allclose(o["tau_s"], t, rtol=0, atol=1e-12):
                    raise SystemExit(f"{kind} channel {c}: τ lists differ: {o['tau_s']} vs {list(t)}")
                worst = max(worst, float(np.max(np.abs(ours - dev) / dev)))
            other_rel[kind] = worst
    max_rel = 0.0
    for c in range(a.channels):
        taus, devs = ref[c][0], ref[c][1]
        ours = np.array(r["adev"][c])
        if len(ours) != len(devs) or not np.allclose(r["tau_s"], taus, rtol=0, atol=1e-12):
            raise SystemExit(f"channel {c}: τ lists differ: {r['tau_s']} vs {list(taus)}")
        max_rel = max(max_rel, float(np.max(np.abs(ours - devs) / devs)))
    input_bytes = a.samples * a.channels * 8
    summary = {
        "samples_per_channel": a.samples,
        "channels": a.channels,
        "taus": len(r["tau_s"]),
        "allantools_s": t_allantools,
        "ratectl_s": r["best_s"],
        "speedup": t_allantools / r["best_s"],
        "ratectl_threads": r["threads"],
        "ratectl_one_core_s": one["best_s"] if one else None,
        "speedup_one_core": t_allantools / one["best_s"] if one else None,
        "ratectl_peak_rss_over_input": r["peak_over_input"],
        "python_peak_rss_over_input": py_peak / input_bytes,
        "max_relative_difference": max_rel,
        "other_kinds_max_relative_difference": other_rel,
        "allantools_version": allantools.__version__ if hasattr(allantools, "__version__") else "?",
    }
    print(f"overlapping ADEV, octave τ ({summary['taus']} points), {a.channels} channels × {a.samples} samples")
    print(f"  allantools oadev      {t_allantools:8.2f} s")
    print(f"  ratectl bench allan   {r['best_s']:8.2f} s   ({r['threads']} threads, best of {r['repeat']})")
    print(f"  speed-up              {summary['speedup']:8.1f} ×")
    if one:
        print(f"  ratectl on one core   {one['best_s']:8.2f} s   (speed-up {summary['speedup_one_core']:.1f} ×)")
    print(f"  ratectl peak memory   {r['peak_over_input']:8.2f} × the input ({input_bytes / 1e6:.0f} MB)")
    print(f"  largest relative difference of the results: {max_rel:.2e}")
    print("  adev, mdev, hdev, ohdev on 10^5 samples, largest relative difference: "
          + ", ".join(f"{k} {v:.1e}" for k, v in other_rel.items()))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
