"""Why the two-stage traction detector (S2) misses more events than the single stage: stage 1's
training against the single stage's, seed for seed, on the recipe's own data.

For each torch seed it trains, with :func:`export.recipes.traction_loss.train_classifier` (the
recipe's loop, epochs and selection), three event gates:

- ``binary``: stage 1 as the recipe trains it, GRIP / EVENT weighed 1 : 1 (the undersampled
  training set is half GRIP, so this is every event window counted once, whatever its type);
- ``binary x5``: the same with the EVENT class weighed 5 × (``train_classifier(weight_scale=(1, 5))``):
  the single stage's GRIP : EVENT loss mass, whose five event classes each weigh as much as GRIP;
- ``6-class``: the single-stage model itself (GRIP + five events, its own class weights), gating on
  P(not GRIP) = 1 − softmax P(GRIP). With the recipe's seed (0) it is the shipped ``traction_gru``.

Each gate is followed by the shipped stage 2 (``models/traction_stage2.edgebundle``, FP32 ONNX through
``edge.runtime``) and scored on the held-out windows like the recipe (false negatives = event windows
called GRIP, GRIP false-positive rate, accuracy, macro F1) at three thresholds: the recipe's rule
(seed 001 §3.3, ``detection − 2 × GRIP FP`` on validation), the same-seed single stage's validation
false-alarm rate (as ``benchmarks/traction_loss.py --equal-fp``), and — an oracle point, for the curve
only — the same-seed single stage's *held-out* false-alarm rate. The same-seed single stage (argmax)
is the reference row. Torch FP32, single-threaded; about 100 s per seed on one shared core.

Usage::

    python benchmarks/traction_stage1.py [--models models] [--seeds 0 1 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import edge.runtime as rt  # noqa: E402


def held_out_threshold(p_event: np.ndarray, is_grip: np.ndarray, fp_rate: float) -> float:
    """The lowest threshold whose held-out GRIP false-positive rate does not exceed ``fp_rate``."""
    grip = np.sort(p_event[is_grip])[::-1]
    k = int(np.floor(fp_rate * len(grip)))
    return float(np.nextafter(grip[k], np.inf)) if k < len(grip) else 0.0


def main(argv=None) -> int:
    from export.recipes.traction_loss import (
        STAGE1_CLASSES,
        RecipeConfig,
        build_datasets,
        classification_report,
        softmax,
        torch_logits,
        train_classifier,
        tune_threshold,
    )
    from export.train import fit_normalisation
    from hil_sim.scenarios.traction import CLASSES

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=str(Path(__file__).resolve().parents[1] / "models"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    base = RecipeConfig()
    data = build_datasets(base)
    norm = fit_normalisation(data.x_train)
    with rt.load(Path(args.models) / "traction_stage2.edgebundle", artifact="model.onnx", num_threads=1) as m:
        stage2 = np.array([np.array(m(data.x_test[i:i + 1]))[0] for i in range(len(data.x_test))]).argmax(1)
    y, yv, runs = data.y_test, data.y_val, data.test_run
    y1, yv1 = (data.y_train != 0).astype(np.int64), (yv != 0).astype(np.int64)
    grid = np.round(np.arange(0.01, 1.0, 0.01), 2)

    def report(pred: np.ndarray, threshold: float | None) -> dict:
        r = classification_report(pred, y, CLASSES, runs)
        return {"threshold": threshold, "false_negatives": r["false_negatives"], "grip_fp_rate": r["grip_fp_rate"],
                "accuracy": r["accuracy"], "macro_f1": r["macro_f1"],
                "missed_by_class": {CLASSES[c]: int(np.sum((y == c) & (pred == 0))) for c in range(1, len(CLASSES))}}

    rows = []
    for seed in args.seeds:
        cfg = RecipeConfig(torch_seed=seed)
        single = train_classifier("traction_gru", cfg, data.x_train, data.y_train, data.x_val, yv, CLASSES, norm,
                                  lambda _m: None)
        lv, lt = torch_logits(single, data.x_val), torch_logits(single, data.x_test)
        val_budget = float(np.mean(lv.argmax(1)[yv == 0] != 0))
        ref = report(lt.argmax(1), None)
        rows.append({"seed": seed, "gate": "single stage (argmax)", "rule": "-", **ref})
        gates = {"6-class": (1 - softmax(lv)[:, 0], 1 - softmax(lt)[:, 0])}
        for label, event_weight in (("binary", 1.0), ("binary x5", 5.0)):
            s1 = train_classifier("traction_stage1", cfg, data.x_train, y1, data.x_val, yv1, STAGE1_CLASSES, norm,
                                  lambda _m: None, weight_scale=(1.0, event_weight))
            gates[label] = (softmax(torch_logits(s1, data.x_val))[:, 1], softmax(torch_logits(s1, data.x_test))[:, 1])
        for label in ("binary", "binary x5", "6-class"):
            pv, pt = gates[label]
            seed_rule, _ = tune_threshold(pv, yv != 0, base.thresholds)
            ok = [t for t in grid if np.mean(pv[yv == 0] >= t) <= val_budget]
            points = {"seed 001 rule": seed_rule, "single's val FP": float(min(ok)) if ok else 0.99,
                      "single's held-out FP (oracle)": held_out_threshold(pt, y == 0, ref["grip_fp_rate"])}
            for rule, t in points.items():
                rows.append({"seed": seed, "gate": label, "rule": rule, **report(np.where(pt >= t, 1 + stage2, 0), t)})
        print(f"[seed {seed}] done", file=sys.stderr)

    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print("| seed | stage 1 | threshold rule | threshold | false negatives | GRIP FP rate | accuracy | macro F1 | missed (SS/LU/PO/LO/US) |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---|")
    for r in rows:
        t = "" if r["threshold"] is None else f"{r['threshold']:.2f}"
        print(f"| {r['seed']} | {r['gate']} | {r['rule']} | {t} | {r['false_negatives']} | {r['grip_fp_rate']:.2%} | "
              f"{r['accuracy']:.4f} | {r['macro_f1']:.3f} | {'/'.join(str(v) for v in r['missed_by_class'].values())} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
