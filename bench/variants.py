"""Beyond-the-paper variants against the release's recipe, fold by fold (issue 12, item 4).

Reads each finished run `VARIANTS/<setting>_<variant>/results.json` and the release-recipe run
of the same setting: `VARIANTS/<setting>_release` (the release recipe retrained on the variants'
machine) where it exists, else `BASELINE/<setting>/results.json`; CP rows always come from the
latter. Checks that the runs differ only in the variant's training options (class weighting, the
threshold rule) and were tested on the same folds (the same test episodes in every fold: the
digests results.json records, else the fold files), and writes, per INSIGHT method, test-label
regime and decode-failure rule: the means of both,
the paired difference and the two-sided Wilcoxon p over the 10 folds (10 folds can reach
p = 0.002), and beside them the best CP method on that metric with the variant's paired p
against it. A variant keeps the release's model architecture (checked: the recipe check
includes the model config), except the feed-forward width (`--d-ff`: it sets the serving cost
per step, `python bench/runtime.py` measures a width against the shipped one) and context across
steps (`--context previous`), and the evaluation's `ensemble` option (all fold models at once,
`insight evaluate --ensemble`). A run named `<setting>_<variant>_seed<N>` is the variant under
training seed N, paired with the recipe's run of that seed (`BASELINE/<setting>_seed<N>`); a
variant run under several seeds also gets a table of its per-seed F1 deltas.

    python bench/variants.py [--baseline docs/results/full] [--variants docs/results/variants]
                             [--out docs/results/variants/variants.md]

Every figure is computed here from `rows[*].per_fold` (and `other_decode_rule.rows`). Not a
timing benchmark: it reads JSON (and the fold files of a run whose results.json has no
test-episode digests) and needs neither torch nor the data.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from insight_core.research.evalstats import paired_wilcoxon
from insight_core.research.fold_store import episode_ids_digest
from insight_core.research.report import NAMES, rows_under_rule

# Training options a variant may change; everything else must equal the baseline's.
VARIANT_OPTIONS = ("class_weight", "threshold", "threshold_value")
# The model's options a variant may change, with the value of a run older than the option: the
# feed-forward width (the serving cost follows it) and context across steps.
MODEL_OPTIONS = {"d_ff": 2048, "context": "none"}
RUN_OPTIONS = ("ensemble",)  # evaluation options a variant may change: score all fold models at once
RULES = ((True, "decode failures ask (as deployed)"), (False, "model only (the paper's setting)"))
METRICS = ("f1", "accuracy", "recall")


class VariantError(ValueError):
    """Bad input: names the field, what was expected and what arrived (the project's rule)."""

    def __init__(self, field: str, expected: str, got: object):
        super().__init__(f"{field}: expected {expected}, got {got}")


def _recipe(config: dict) -> dict:
    train = {k: v for k, v in config["train"].items() if k not in VARIANT_OPTIONS}
    train["model"] = {k: v for k, v in train["model"].items() if k not in MODEL_OPTIONS}
    rest = {k: v for k, v in config.items()
            if k not in ("train", "methods", "save_models", "models_from", *RUN_OPTIONS)}
    return {"train": train, **rest}


def options(config: dict) -> dict:
    """The variant options of a run's config (a run older than an option has its default)."""
    defaults = {"class_weight": "none", "threshold": "fixed", "threshold_value": 0.5}
    model = {k: config["train"]["model"].get(k, default) for k, default in MODEL_OPTIONS.items()}
    run = {k: config.get(k, False) for k in RUN_OPTIONS}
    return {k: config["train"].get(k, defaults[k]) for k in VARIANT_OPTIONS} | model | run


def _test_ids(run: Path, results: dict) -> list[str]:
    """Per fold, the digest of its test episode ids: as results.json records it, or, for a run
    written before it did, from the run's fold files (which are not committed)."""
    recorded = [f.get("test_episodes_sha256") for f in results.get("folds", [])]
    if recorded and all(recorded):
        return recorded
    files = sorted((run / "folds").glob("fold_*.json"), key=lambda p: int(p.stem.split("_")[1]))
    return [episode_ids_digest(json.loads(p.read_text())["test_episode_ids"]) for p in files]


def check_pair(base_dir: Path, base: dict, var_dir: Path, var: dict) -> None:
    if _recipe(base["config"]) != _recipe(var["config"]):
        raise VariantError(f"{var_dir}/results.json.config",
                           f"the recipe of {base_dir} except "
                           f"{[*VARIANT_OPTIONS, *MODEL_OPTIONS, *RUN_OPTIONS]}",
                           "another recipe")
    if base["data"]["sources"] != var["data"]["sources"]:
        raise VariantError(f"{var_dir}/results.json.data.sources", str(base["data"]["sources"]),
                           var["data"]["sources"])
    if _test_ids(base_dir, base) != _test_ids(var_dir, var):
        raise VariantError(f"{var_dir}/results.json.folds", f"the test episodes of {base_dir}", "others")


def compare(base: dict, var: dict, cp_run: dict) -> list[dict]:
    """Per variant row and metric: both means, the paired delta and p, and `cp_run`'s best CP
    method on that metric (context: does the variant close a gap to CP?)."""
    out = []
    for asks, _ in RULES:
        b_rows, v_rows, cp_rows = (rows_under_rule(r, asks) for r in (base, var, cp_run))
        for (method, labels), vr in v_rows.items():
            br = b_rows[(method, labels)]
            for metric in METRICS:
                a = np.asarray(vr["per_fold"][metric], dtype=float)
                b = np.asarray(br["per_fold"][metric], dtype=float)
                _, p, n = paired_wilcoxon(a, b)
                cp = {m: np.asarray(r["per_fold"][metric], dtype=float) for (m, t), r in cp_rows.items()
                      if m.startswith("cp-") and t == labels}
                best_cp = max(cp, key=lambda m: np.nanmean(cp[m])) if cp else None
                row = {"decode_failed_asks": asks, "method": method, "test_labels": labels,
                       "metric": metric, "baseline": float(np.nanmean(b)), "variant": float(np.nanmean(a)),
                       "delta": float(np.nanmean(a - b)), "p_value": p, "n_folds": n, "best_cp": best_cp}
                if best_cp is not None:
                    row |= {"best_cp_mean": float(np.nanmean(cp[best_cp])),
                            "p_vs_best_cp": paired_wilcoxon(a, cp[best_cp])[1]}
                out.append(row)
    return out


def discover(baseline: Path, variants: Path) -> dict[str, dict]:
    found = {}
    for var_dir in sorted(p for p in variants.iterdir() if (p / "results.json").is_file()):
        settings = (q.name for q in baseline.iterdir() if not re.search(r"_seed\d+$", q.name))
        setting = next((s for s in sorted(settings, key=len, reverse=True)
                        if var_dir.name.startswith(s + "_")), None)
        if setting is None:
            raise VariantError(str(var_dir), f"a folder <setting>_<variant> with <setting> in {baseline}",
                               var_dir.name)
        variant = var_dir.name[len(setting) + 1:]
        # `<variant>_seed<N>`: the variant under another seed, against the release recipe's run of
        # that seed (`BASELINE/<setting>_seed<N>`, `VARIANTS/<setting>_release_seed<N>` if present).
        seed = re.fullmatch(r"(.+)_seed(\d+)", variant)
        suffix = f"_seed{seed.group(2)}" if seed else ""
        full_dir = baseline / f"{setting}{suffix}"
        # The release recipe retrained beside the variants (same machine) is their baseline when
        # present: training is not bit-reproducible across CPUs. It is itself compared with the
        # committed run (the cross-machine spread); CP comes from the committed run either way.
        release_dir = variants / f"{setting}_release{suffix}"
        same_machine = variant != "release" and (release_dir / "results.json").is_file()
        base_dir = release_dir if same_machine else full_dir
        full = json.loads((full_dir / "results.json").read_text())
        base = json.loads((base_dir / "results.json").read_text())
        var = json.loads((var_dir / "results.json").read_text())
        check_pair(full_dir, full, var_dir, var)
        check_pair(base_dir, base, var_dir, var)
        found[var_dir.name] = {"setting": setting, "variant": seed.group(1) if seed else variant,
                               "seed": var["config"]["train"]["seed"], "baseline": str(base_dir),
                               "options": options(var["config"]), "seconds": var["seconds"],
                               "models_from": var["config"].get("models_from"),
                               "rows": compare(base, var, full)}
    return found


def find_row(rows: list[dict], method: str, labels: str, metric: str, asks: bool) -> dict:
    """The row of `compare` for one method, test-label regime, metric and decode rule."""
    return next(r for r in rows if (r["method"], r["test_labels"], r["metric"], r["decode_failed_asks"])
                == (method, labels, metric, asks))


def seed_rows(found: dict[str, dict]) -> list[dict]:
    """A variant run under several seeds: its F1 delta per seed (strong test labels, both rules),
    beside the mean over the seeds; each seed is paired with the release recipe of that seed."""
    runs: dict[tuple[str, str], list[dict]] = {}
    for run in found.values():
        runs.setdefault((run["setting"], run["variant"]), []).append(run)
    out = []
    for (setting, variant), group in runs.items():
        if len(group) < 2:
            continue
        for asks, _ in RULES:
            for method in sorted({r["method"] for r in group[0]["rows"]}):
                per_seed = []
                for run in sorted(group, key=lambda r: r["seed"]):
                    row = find_row(run["rows"], method, "strong", "f1", asks)
                    per_seed.append({"seed": run["seed"], **{k: row[k] for k in
                                                             ("baseline", "variant", "delta", "p_value")}})
                deltas = [r["delta"] for r in per_seed]
                out.append({"setting": setting, "variant": variant, "method": method,
                            "decode_failed_asks": asks, "seeds": per_seed,
                            "mean_delta": float(np.mean(deltas)), "seed_std_delta": float(np.std(deltas))})
    return out


def markdown(found: dict[str, dict], seeds: list[dict]) -> str:
    lines = ["# Variants against the release's recipe (10 release folds, paired two-sided Wilcoxon)", "",
             "Generated by `python bench/variants.py`. Baseline: the release's recipe, same folds, same "
             "seed, retrained on the variants' machine (`<setting>_release`) where that run exists; "
             "`<setting>_release` itself is compared with the committed run of `docs/results/full` "
             "(trained on another CPU: training is not bit-reproducible across CPUs, so that row is "
             "the machine's spread). delta = mean over folds of (variant - baseline).", ""]
    if seeds:
        lines += ["## Variants under several seeds (F1, strong test labels)", "",
                  "Each seed's variant is paired with the release recipe of the same seed, fold by fold; "
                  "std: the population std of the per-seed deltas.", "",
                  "| setting | variant | method | decode rule | per seed: baseline -> variant (delta, p) "
                  "| mean delta | seed std |", "|---" * 7 + "|"]
        for r in seeds:
            per = "; ".join(f"{s['seed']}: {s['baseline']:.3f} -> {s['variant']:.3f} "
                            f"({s['delta']:+.3f}, p={s['p_value']:.3f})" for s in r["seeds"])
            rule = "decode failures ask" if r["decode_failed_asks"] else "model only"
            lines.append(f"| {r['setting']} | {r['variant']} | {NAMES[r['method']]} | {rule} | {per} | "
                         f"{r['mean_delta']:+.3f} | {r['seed_std_delta']:.3f} |")
        lines.append("")
    for run in found.values():
        opts = ", ".join(f"{k}={v}" for k, v in run["options"].items())
        reused = f" (the fold models of `{run['models_from']}`: no training)" if run["models_from"] else ""
        lines += [f"## {run['setting']}: {run['variant']}, seed {run['seed']} ({opts})", "",
                  f"Baseline `{run['baseline']}`. Wall time {run['seconds']:.0f} s{reused}.", ""]
        for asks, rule in RULES:
            lines += [f"{rule}:", "",
                      "| method | test labels | metric | baseline | variant | delta | p "
                      "| best CP (baseline run) | p, variant vs that CP |", "|---" * 9 + "|"]
            for r in run["rows"]:
                if r["decode_failed_asks"] == asks:
                    cp = (f"{NAMES[r['best_cp']]} {r['best_cp_mean']:.3f} | {r['p_vs_best_cp']:.3f}"
                          if r["best_cp"] else "- | -")
                    lines.append(f"| {NAMES[r['method']]} | {r['test_labels']} | {r['metric']} | "
                                 f"{r['baseline']:.3f} | {r['variant']:.3f} | {r['delta']:+.3f} | "
                                 f"{r['p_value']:.3f} | {cp} |")
            lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, default=Path("docs/results/full"))
    ap.add_argument("--variants", type=Path, default=Path("docs/results/variants"))
    ap.add_argument("--out", type=Path, default=Path("docs/results/variants/variants.md"))
    args = ap.parse_args(argv)
    try:
        found = discover(args.baseline, args.variants)
    except (VariantError, OSError, KeyError, json.JSONDecodeError) as exc:
        print(f"variants: {exc}", file=sys.stderr)
        return 2
    seeds = seed_rows(found)
    args.out.write_text(markdown(found, seeds) + "\n")
    doc = {"runs": found, "seeds": seeds}
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out} and {args.out.with_suffix('.json')} ({len(found)} variant runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
