"""Benchmark: Gaussian-process fit on 4000 points x 6 inputs, prediction of 10^5 points.

Targets (issue 6): fit <= 120 s on 2 cores, prediction of 10^5 points <= 2 s. The GP fits its
hyperparameters on a seeded subset (``max_hyper_points``) and is then conditioned on all
points (see calibrate.models.gp). Also reports the accuracy on held-out points and the time
of 10^4 predictions with standard deviation. Prints a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def truth(X: np.ndarray) -> np.ndarray:
    """A smooth 6-input test response (engine-map like: interactions, curvature)."""
    return (
        np.exp(0.8 * X[:, 0])
        + np.sin(3 * X[:, 1]) * X[:, 2]
        + (X[:, 3] - 0.4) ** 2
        + 0.5 * X[:, 4] * X[:, 5]
        + 0.2 * np.cos(4 * X[:, 5])
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=4000)
    ap.add_argument("--inputs", type=int, default=6)
    ap.add_argument("--predict", type=int, default=100_000)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from calibrate.models import GaussianProcessSurrogate

    rng = np.random.default_rng(args.seed)
    X = rng.uniform(size=(args.points, args.inputs))
    y = truth(X) + args.noise * rng.normal(size=args.points)
    Xp = rng.uniform(size=(args.predict, args.inputs))
    # compile the prediction kernels outside the timings (one-off JIT, cached on disk)
    warm = GaussianProcessSurrogate(n_restarts=0).fit(X[:50], y[:50])
    warm.predict(Xp[:10])
    warm.predict(Xp[: 100_000 // 50 + 5000])

    t0 = time.perf_counter()
    gp = GaussianProcessSurrogate(random_state=args.seed).fit(X, y)
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pred = gp.predict(Xp)
    predict_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, sd = gp.predict(Xp[:10_000], return_std=True)
    predict_std_s = time.perf_counter() - t0
    rmse = float(np.sqrt(np.mean((pred - truth(Xp)) ** 2)))
    out = {
        "benchmark": "gp_fit",
        "points": args.points,
        "inputs": args.inputs,
        "hyper_points": gp.n_hyper_points_,
        "fit_s": round(fit_s, 2),
        "fit_target_s": 120.0,
        "fit_met": fit_s <= 120.0,
        "predict_points": args.predict,
        "predict_s": round(predict_s, 3),
        "predict_target_s": 2.0,
        "predict_met": predict_s <= 2.0,
        "predict_std_10k_s": round(predict_std_s, 3),
        "test_rmse": round(rmse, 5),
        "noise_sd": args.noise,
        "response_sd": round(float(np.std(y)), 4),
        "mean_predicted_sd": round(float(sd.mean()), 5),
    }
    sys.stderr.write("".join(f"{k:>22}: {v}\n" for k, v in out.items()))
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
