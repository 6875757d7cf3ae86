#!/usr/bin/env python3
"""Pools the thermal model's z against the simulator's truth over the runs of scripts/thermal-coverage.sh.

For every run JSON in DIR (PROFILE-seedN.json), every parameter of `thermal.truth_comparison` and every block
temperature: z = (model − truth)/σ, as the run reported it. Alongside, from the same runs' block calibrations,
the z the lowest-BIC order alone would give (what ratectl reported before it averaged the orders), refitted
here by weighted least squares so that both columns judge the same data.

    python3 scripts/thermal_coverage.py DIR [PROFILE ...]
"""
import glob
import json
import math
import os
import sys


def solve(a, b):
    """Solves a·x = b (a small, symmetric positive definite) by Gaussian elimination; returns x and a⁻¹."""
    n = len(a)
    m = [row[:] + [b[i]] + [1.0 if j == i else 0.0 for j in range(n)] for i, row in enumerate(a)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        m[c], m[p] = m[p], m[c]
        for r in range(n):
            if r != c:
                f = m[r][c] / m[c][c]
                m[r] = [x - f * y for x, y in zip(m[r], m[c])]
    x = [m[i][n] / m[i][i] for i in range(n)]
    inv = [[m[i][n + 1 + j] / m[i][i] for j in range(n)] for i in range(n)]
    return x, inv


def selected_order_z(temps, values, sigmas, t_ref, truth):
    """The lowest-BIC order's polynomial (orders 0..min(3, n−2), covariance scaled by max(1, χ²/dof)), in its
    own σ against the truth at each temperature."""
    n = len(temps)
    h = max(max(abs(t - t_ref) for t in temps), 1.0)
    u = [(t - t_ref) / h for t in temps]
    best = None
    for k in range(min(3, n - 2) + 1):
        rows = [[u[i] ** j / sigmas[i] for j in range(k + 1)] for i in range(n)]
        rhs = [values[i] / sigmas[i] for i in range(n)]
        ata = [[sum(r[a] * r[b] for r in rows) for b in range(k + 1)] for a in range(k + 1)]
        atb = [sum(r[a] * y for r, y in zip(rows, rhs)) for a in range(k + 1)]
        x, cov = solve(ata, atb)
        chi2 = sum((sum(r[j] * x[j] for j in range(k + 1)) - y) ** 2 for r, y in zip(rows, rhs))
        bic = chi2 + (k + 1) * math.log(n)
        if best is None or bic < best[0]:
            best = (bic, k, x, cov, max(1.0, chi2 / (n - k - 1)))
    _, k, x, cov, scale = best
    out = []
    for t, ui in zip(temps, u):
        p = [ui ** j for j in range(k + 1)]
        value = sum(pj * xj for pj, xj in zip(p, x))
        var = scale * sum(p[a] * cov[a][b] * p[b] for a in range(k + 1) for b in range(k + 1))
        d = t - t_ref
        true_value = sum(c * d ** j for j, c in enumerate(truth))
        out.append((value - true_value) / math.sqrt(var))
    return out


def lookup(cal, name):
    sensor, field, axis = name.split(".")
    return cal[sensor][field]["xyz".index(axis)]


def summary(label, zs):
    z = [v for v, _ in zs]
    rms = math.sqrt(sum(v * v for v in z) / len(z))
    beyond = sum(1 for v in z if abs(v) > 3) / len(z)
    worst = max(zs, key=lambda e: abs(e[0]))
    return f"  {label:<22} {len(z):>5} z: RMS {rms:.3f}, {100 * beyond:.2f} % beyond 3, largest |z| {abs(worst[0]):.2f} ({worst[1]})"


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    out = sys.argv[1]
    profiles = sys.argv[2:] or sorted({os.path.basename(f).split("-seed")[0] for f in glob.glob(f"{out}/*-seed*.json")})
    failed = False
    for profile in profiles:
        files = sorted(glob.glob(f"{out}/{profile}-seed*.json"))
        if not files:
            print(f"{profile}: no runs in {out}", file=sys.stderr)
            failed = True
            continue
        now, before, undecided, share = [], [], 0, []
        for f in files:
            seed = os.path.basename(f)[len(profile) + 1 : -5]
            try:
                t = json.load(open(f))["thermal"]
            except (json.JSONDecodeError, KeyError) as e:
                print(f"{f}: not a thermal run's JSON ({e})", file=sys.stderr)
                failed = True
                continue
            temps = [b["temp_c"] for b in t["blocks"]]
            t_ref = t["thermal_calibration"]["reference_temp_c"]
            params = {p["name"]: p for p in t["thermal_calibration"]["parameters"]}
            for c in t["truth_comparison"]:
                name = c["name"]
                where = lambda i: f"{name}, {seed}, {temps[i]:.1f} °C"
                now += [(z, where(i)) for i, z in enumerate(c["z_at_temperatures"])]
                values = [lookup(b["calibration"], name) for b in t["blocks"]]
                sigmas = [lookup(b["calibration"]["sigma"], name) for b in t["blocks"]]
                zb = selected_order_z(temps, values, sigmas, t_ref, c["truth"])
                before += [(z, where(i)) for i, z in enumerate(zb)]
                choice = params[name].get("order_choice")
                if choice:
                    undecided += not choice["distinguished"]
                    share.append(choice["variance_share"])
        print(f"{profile}: {len(files)} runs, {len(now) // max(len(files), 1)} parameter-temperature pairs each")
        print(summary("as reported", now))
        print(summary("lowest-BIC order alone", before))
        if share:
            print(f"  orders not told apart in {undecided} of {len(share)} parameter fits; "
                  f"mean share of σ² from the order {100 * sum(share) / len(share):.0f} %")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
