"""``table2`` — runtime and gradient steps per method, with speed-ups relative to Retrain (the paper's Table 2).

Nothing is trained here: the numbers are the unlearning stages' own records (``UnlearningResult.wall_time_s``
and ``gradient_steps``), read from the JSON another experiment wrote (``--source``: a ``table1-*``,
``table4-*``, ``behaviour-*`` or ``table3-*`` JSON). Without a source, the behaviour-level experiment runs (or
is resumed) on the suite first — Ant-Dir by default, as in the paper — and its stages are reused.

Per setting (a D_f fraction, or "forget one task") and method, averaged over seeds: gradient steps, wall time,
milliseconds per gradient step, and the speed-ups Retrain time / method time and Retrain steps / method steps.
The paper's Ant-Dir minutes and steps are printed beside ours. Our wall time covers the unlearning call only
(Fisher estimation included, evaluation and audits excluded); the paper does not say what its minutes cover
(its 26 min for 200 fine-tuning steps suggest set-up and evaluation are included).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rff_core.experiments.context import ExperimentContext
from rff_core.experiments.paper import METHOD_NAMES, PAPER_TABLE2
from rff_core.experiments.report import Report, Section, aggregate, cell, write_report

__all__ = ["run_table2", "table2_from_payload"]


def table2_from_payload(source: Mapping[str, Any], out: str | Path, *, source_path: str = "") -> Report:
    """Write ``table2-<suite>.md/.json`` under ``out`` from another experiment's JSON document."""
    runs = [r for r in source["runs"] if r.get("gradient_steps") is not None]
    if not runs:
        raise ValueError(f"{source_path or 'the source'} holds no unlearning runs (only models before unlearning)")
    suite = source["suite"]
    paper = PAPER_TABLE2["ant-dir"]
    settings = list(dict.fromkeys(r["setting"] for r in runs))
    methods = list(dict.fromkeys(r["method"] for r in runs))
    columns = ["setting", "method", "gradient steps", "time (s)", "ms / step", "speed-up (time)", "speed-up (steps)",
               "paper time (min)", "paper GS"]
    rows = []
    for setting in settings:
        base = [r for r in runs if r["setting"] == setting and r["method"] == "retrain"]
        retrain_time = aggregate(base, "wall_time_s")[0]
        retrain_steps = aggregate(base, "gradient_steps")[0]
        for method in methods:
            picked = [r for r in runs if r["setting"] == setting and r["method"] == method]
            if not picked:
                continue
            time_s = aggregate(picked, "wall_time_s")
            steps = aggregate(picked, "gradient_steps")
            per_step = aggregate(picked, lambda r: 1000 * r["wall_time_s"] / r["gradient_steps"]
                                 if r["gradient_steps"] else None)
            ref = paper.get(method, {})
            rows.append({
                "setting": setting,
                "method": METHOD_NAMES.get(method, method),
                "gradient steps": cell(steps, digits=0),
                "time (s)": cell(time_s, digits=2),
                "ms / step": cell(per_step, digits=1),
                "speed-up (time)": cell((retrain_time / time_s[0], None, 1) if retrain_time and time_s[0] else
                                        (None, None, 0), digits=1, suffix="×"),
                "speed-up (steps)": cell((retrain_steps / steps[0], None, 1) if retrain_steps and steps[0] else
                                         (None, None, 0), digits=1, suffix="×"),
                "paper time (min)": ref.get("minutes"),
                "paper GS": ref.get("gradient_steps"),
            })
    budgets = source.get("budgets", {})
    header = [
        f"- source: {source_path or 'in-process'} ({source.get('experiment')} on {suite}, profile "
        f"**{source.get('profile', {}).get('name')}**, seeds {budgets.get('seeds')})",
        f"- budgets: base agent {budgets.get('train_steps')} steps, Retrain {budgets.get('retrain_steps')} steps "
        "(paper: 100k); the paper's numbers are Ant-Dir's",
    ]
    payload = {"experiment": "table2", "suite": suite, "source": source_path,
               "source_experiment": source.get("experiment"), "budgets": budgets, "runs": runs, "paper": paper}
    return write_report(out, f"table2-{suite}", f"Table 2 — runtime and gradient steps, {suite}", header,
                        [Section("Runtime & gradient steps (Table 2)", rows, columns,
                                 "Speed-ups are Retrain's value divided by the method's, in the same setting.")],
                        payload)


def run_table2(ctx: ExperimentContext, *, source: str | Path | None = None, task: int | None = None) -> Report:
    """Table 2 from ``source`` (a JSON path), or from the behaviour-level experiment run on ``ctx.suite``."""
    if source is not None:
        path = Path(source)
        doc = json.loads(path.read_text())
        if "runs" not in doc or "suite" not in doc:
            raise ValueError(f"{path} is not an experiment JSON (it has no 'runs' / 'suite')")
        return table2_from_payload(doc, ctx.out, source_path=str(path))
    from rff_core.experiments.behaviour import run_behaviour

    report = run_behaviour(ctx, task=task)
    return table2_from_payload(report.payload, ctx.out, source_path=str(report.json_path))
