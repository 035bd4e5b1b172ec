"""Tables of an evaluation, shaped like the paper's appendix tables: Markdown and LaTeX.

Cells are `mean ± std` over folds; the best mean of each column is bold (lower is better for
time to first help, flags on successes and the success flag rate; higher elsewhere). A results
document with `threshold_free` (runs since issue 30) gets two more tables: the metrics without a
threshold and at the matched operating point, and their Wilcoxon tests against INSIGHT; an older
document's tables are what they were.
"""

from __future__ import annotations

import math

NAMES = {
    "insight-strong": "Strong Superv.",
    "insight-weak": "Weak Superv.",
    "cp-s-entropy": "CP-S (entropy)",
    "cp-s-perplexity": "CP-S (perplex)",
    "cp-w-entropy": "CP-W (entropy)",
    "cp-w-perplexity": "CP-W (perplex)",
    "ask-always": "Ask always",
    "task-prior-s": "Task prior (S)",
    "task-prior-w": "Task prior (W)",
    "step-length-s": "Step length (S)",
    "step-length-w": "Step length (W)",
    "logistic-s": "Logistic (S)",
    "logistic-w": "Logistic (W)",
    "windowed-entropy-s": "Windowed entropy (S)",
    "windowed-entropy-w": "Windowed entropy (W)",
}
HELP_COLUMNS = (
    ("accuracy", "Acc."),
    ("precision", "Prec."),
    ("recall", "Rec."),
    ("f1", "F1"),
    ("roc_auc", "ROC-AUC"),
    ("pr_auc", "PR-AUC"),
)
REALTIME_COLUMNS = (
    ("ttfh", "TTFH (fail)"),
    ("ttfh_normalized", "TTFH/len (fail)"),
    ("flags_per_success", "Triggers (succ)"),
    ("flags_per_failure", "Triggers (fail)"),
    ("flag_rate_success", "Trigger rate (succ)"),
    ("flag_rate_failure", "Trigger rate (fail)"),
    ("success_purity", "Success purity"),
    ("failure_detection", "Failure detection"),
)
THRESHOLD_FREE_COLUMNS = (
    ("step_roc_auc", "ROC-AUC"),
    ("step_pr_auc", "PR-AUC"),
    ("within_step_roc_auc", "ROC-AUC in task"),
    ("episode_roc_auc", "Ep. ROC-AUC"),
    ("within_episode_roc_auc", "Ep. ROC-AUC in task"),
    ("op_help_step_recall", "Help rec. @op"),
    ("op_failure_recall", "Fail rec. @op"),
    ("op_false_ask_rate", "False ask @op"),
    ("lead_to_help", "Lead to help"),
    ("lead_to_end", "Lead to end"),
)
LOWER_IS_BETTER = {"ttfh", "ttfh_normalized", "flags_per_success", "flag_rate_success", "op_false_ask_rate"}
# Detection lead is reported, not ranked: a larger lead is earlier, but asking always is earliest.
NOT_RANKED = {"lead_to_help", "lead_to_end"}


def _cell(mean, std, latex: bool) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "--" if latex else "n/a"
    pm = r" $\pm$ " if latex else " ± "
    return f"{mean:.3f}{pm}{std or 0.0:.3f}"


def _table(rows: list[dict], columns, caption: str, latex: bool) -> str:
    best = {}
    for key, _ in columns:
        if key in NOT_RANKED:
            continue
        values = [r["mean"].get(key) for r in rows if r["mean"].get(key) is not None]
        values = [v for v in values if not math.isnan(v)]
        if values:
            best[key] = min(values) if key in LOWER_IS_BETTER else max(values)
    lines = []
    if latex:
        lines += [
            r"\begin{table*}[htbp!]",
            r"\centering",
            r"\small",
            r"\begin{tabular}{l" + "c" * len(columns) + "}",
            r"\toprule",
            "Method & " + " & ".join(title for _, title in columns) + r" \\",
            r"\midrule",
        ]
    else:
        lines += [
            f"**{caption}**",
            "",
            "| Method | " + " | ".join(t for _, t in columns) + " |",
            "|---" * (len(columns) + 1) + "|",
        ]
    for r in rows:
        cells = []
        for key, _ in columns:
            m, s = r["mean"].get(key), r["std"].get(key)
            text = _cell(m, s, latex)
            if m is not None and best.get(key) is not None and abs(m - best[key]) < 5e-4:
                text = rf"\textbf{{{text}}}" if latex else f"**{text}**"
            cells.append(text)
        name = NAMES.get(r["method"], r["method"])
        lines.append(
            f"{name} & " + " & ".join(cells) + r" \\" if latex else f"| {name} | " + " | ".join(cells) + " |"
        )
    if latex:
        lines += [
            r"\bottomrule",
            r"\end{tabular}",
            r"\vspace{3pt}",
            rf"\caption{{{caption}}}",
            r"\end{table*}",
        ]
    return "\n".join(lines) + "\n"


def rows_under_rule(results: dict, decode_failed_asks: bool) -> dict[tuple[str, str], dict]:
    """A results document's rows under one decode-failure rule, by (method, test labels); empty
    when the document holds no rows under that rule (older runs kept only the configured one)."""
    if results["config"].get("decode_failed_asks", True) == decode_failed_asks:
        rows = results["rows"]
    else:
        other = results.get("other_decode_rule")
        if not other or other.get("decode_failed_asks") != decode_failed_asks:
            return {}
        rows = other["rows"]
    return {(r["method"], r["test_labels"]): r for r in rows}


def decode_rule_table(results: dict) -> str:
    """Markdown: F1 and accuracy of every method and test labels under both decode-failure rules
    (as deployed: decode failures ask for help; as in the paper: the method's own flags)."""
    other = results.get("other_decode_rule")
    if not other:
        return ""
    asks = results["config"].get("decode_failed_asks", True)
    views = {asks: results["rows"], other["decode_failed_asks"]: other["rows"]}
    lines = [
        "**Headline under both decode-failure rules (mean ± std over folds)**",
        "",
        "| Method | Test | F1, decode failures ask | F1, model only "
        "| Acc., decode failures ask | Acc., model only |",
        "|---|---|---|---|---|---|",
    ]
    for with_rule, without in zip(views[True], views[False]):
        cells = [
            _cell(view["mean"].get(k), view["std"].get(k), False)
            for k in ("f1", "accuracy")
            for view in (with_rule, without)
        ]
        name = NAMES.get(with_rule["method"], with_rule["method"])
        lines.append(f"| {name} | {with_rule['test_labels']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def threshold_free_tables(results: dict, latex: bool) -> list[str]:
    """The threshold-free / matched-operating-point table and (Markdown) its Wilcoxon tests."""
    tf = results.get("threshold_free")
    if not tf:
        return []
    share = f"{100 * tf['max_success_ask']:.0f} %"
    caption = (f"Without a threshold (step ROC/PR-AUC; in task: macro mean over tasks with both classes) "
               f"and at the matched operating point (@op: at most {share} of success episodes ask, chosen "
               f"on the test scores); lead: mean steps from the first flag (the method's own threshold) "
               f"to the first labelled help step and to the end of flagged failed episodes. "
               f"Mean ± std over folds.")
    if latex:
        caption = caption.replace("±", r"$\pm$").replace("%", r"\%")
    parts = [_table(tf["rows"], THRESHOLD_FREE_COLUMNS, caption, latex)]
    if not latex and tf.get("wilcoxon"):
        lines = [
            "**Paired two-sided Wilcoxon across folds, INSIGHT against every baseline (difference: "
            "INSIGHT minus baseline, mean over folds; * p < 0.05, ** p < 0.01)**",
            "",
            "| Metric | Model | Baseline | difference | p | |",
            "|---|---|---|---|---|---|",
        ]
        for t in tf["wilcoxon"]:
            p = "n/a" if t["p_value"] is None else f"{t['p_value']:.4f}"
            d = "n/a" if t["mean_difference"] is None else f"{t['mean_difference']:+.3f}"
            lines.append(f"| {t['metric']} | {NAMES.get(t['method'], t['method'])} | "
                         f"{NAMES.get(t['baseline'], t['baseline'])} | {d} | {p} | {t['stars']} |")
        parts.append("\n".join(lines) + "\n")
    return parts


def tables(results: dict, latex: bool) -> str:
    """All tables of a results document, in Markdown or LaTeX."""
    beta = results["config"]["beta"]
    parts = []
    if not latex and results.get("other_decode_rule"):
        parts.append(decode_rule_table(results))
    for labels in ("strong", "weak"):
        rows = [r for r in results["rows"] if r["test_labels"] == labels]
        what = r"\textbf{Test=" + labels.upper() + "}" if latex else f"Test={labels.upper()}"
        parts.append(
            _table(
                rows,
                HELP_COLUMNS,
                f"Help detection on {what} labels and CP (beta = {beta:.2f}). Mean ± std over folds.".replace(
                    "beta", r"$\beta$" if latex else "beta"
                ).replace("±", r"$\pm$" if latex else "±"),
                latex,
            )
        )
    parts.append(
        _table(
            results["realtime"],
            REALTIME_COLUMNS,
            "Real-time early and frequency characteristics (mean ± std across folds).".replace(
                "±", r"$\pm$" if latex else "±"
            ),
            latex,
        )
    )
    sig = [t for t in results["wilcoxon"] if t["metric"] in ("accuracy", "f1")]
    if sig and not latex:
        lines = [
            "**Paired two-sided Wilcoxon across folds (* p < 0.05, ** p < 0.01)**",
            "",
            "| Test | Metric | Model | Baseline | p | |",
            "|---|---|---|---|---|---|",
        ]
        for t in sig:
            p = "n/a" if t["p_value"] is None else f"{t['p_value']:.4f}"
            lines.append(
                f"| {t['test_labels']} | {t['metric']} | {NAMES[t['method']]} | "
                f"{NAMES[t['baseline']]} | {p} | {t['stars']} |"
            )
        parts.append("\n".join(lines) + "\n")
    parts += threshold_free_tables(results, latex)
    return "\n".join(parts)
