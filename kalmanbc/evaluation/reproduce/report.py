"""The reproduction's report: results.md rendered from a template and the data, and the plots.

The words of results.md live in ``report.md`` beside this module, in named blocks with ``$name``
fields (:class:`string.Template`); this module only formats numbers and tables into those fields,
so no prose sits in code beside the figures it describes. The plots (matplotlib PNG, written
atomically) are the reliability diagrams, learning curves and return distributions per setting.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from functools import cache
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from kalmanbc._io import save_png
from kalmanbc.calibration.metrics import plot_reliability_diagram
from kalmanbc.calibration.selective import plot_risk_coverage
from kalmanbc.evaluation.confidence import calibrator_rows, chosen_label, probe_rows
from kalmanbc.evaluation.reproduce.settings import MODEL_NAMES, STAGES

__all__ = [
    "NOT_RECORDED",
    "TABLE_44",
    "deployed_calibrator",
    "render_markdown",
    "results_summary",
    "template_blocks",
    "write_plots",
]

#: the settings whose rows make up the thesis's Table 4.4
TABLE_44 = ("cartpole-v0", "acrobot-v1")


# --------------------------------------------------------------------------- plots
_COLORS = {"ff": "tab:blue", "lstm": "tab:orange", "dkf": "tab:green"}


def _figure(ncols: int, width: float = 4.6, height: float = 3.8) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols, squeeze=False)[0]


def _save_png(fig: Any, path: Path) -> None:
    save_png(fig, path, dpi=90)


def write_plots(plot_dir: Path, results: Mapping[str, Any]) -> dict[str, list[str]]:
    """Per setting: reliability diagrams (one per model, raw and scaled, pooled over trials),
    learning curves, return distributions and risk-coverage curves. Returns the file names by
    kind."""
    from matplotlib.ticker import MaxNLocator

    names: dict[str, list[str]] = {
        "reliability": [],
        "learning_curves": [],
        "returns": [],
        "risk_coverage": [],
    }
    for s, sres in results["settings"].items():
        models = sres["models"]
        for m, mres in models.items():
            t = mres["offline"]["temperature"]["mean"]
            path = plot_dir / f"reliability_{s}_{m}.png"
            plot_reliability_diagram(
                path,
                {
                    "raw": mres["offline"]["raw"]["reliability_pooled"],
                    f"scaled (mean T {t:.2f})": mres["offline"]["scaled"]["reliability_pooled"],
                },
                title=f"{sres['title']}: {MODEL_NAMES[m]}, test set, all trials pooled",
            )
            names["reliability"].append(path.name)
        # learning curves: validation accuracy and loss per epoch, each trial thin, mean thick
        fig, axes = _figure(2)
        for m, mres in models.items():
            curves = mres["training"]["curves"]
            for key, ax in zip(("val_accuracy", "val_loss"), axes, strict=True):
                for c in curves:
                    ax.plot(c["epoch"], c[key], color=_COLORS[m], alpha=0.25, linewidth=0.8)
                n = min(len(c["epoch"]) for c in curves)
                mean = np.mean([c[key][:n] for c in curves], axis=0)
                # The legend shows the thick mean line, not a hairline of one trial; markers
                # keep a one-epoch curve visible.
                ax.plot(range(n), mean, color=_COLORS[m], linewidth=2, marker="o",
                        markersize=3, label=MODEL_NAMES[m])  # fmt: skip
        n_epochs = max(
            len(c["epoch"]) for mres in models.values() for c in mres["training"]["curves"]
        )
        axes[0].set(xlabel="epoch", ylabel="validation accuracy", title=sres["title"])
        axes[1].set(xlabel="epoch", ylabel="validation NLL", title="thin: trials, thick: mean")
        for ax in axes:
            # epochs are whole numbers: integer ticks only
            ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
            ax.set_xlim(-0.5, max(n_epochs - 0.5, 0.5))
            ax.legend(fontsize=9, framealpha=0.9)
        path = plot_dir / f"learning_curves_{s}.png"
        _save_png(fig, path)
        names["learning_curves"].append(path.name)
        # return distributions: per-episode returns of every trial pooled; the same bins and
        # axes for every model, so the panels compare at a glance
        fig, axes = _figure(len(models), width=3.6)
        pooled = {
            m: np.concatenate(
                [np.asarray(r) for r in mres["online"][mres["primary_mode"]]["_returns"]]
            )
            for m, mres in models.items()
        }
        edges = np.histogram_bin_edges(np.concatenate(list(pooled.values())), bins=40)
        for ax, (m, mres) in zip(axes, models.items(), strict=True):
            on = mres["online"][mres["primary_mode"]]
            ax.hist(pooled[m], bins=edges, color=_COLORS[m], alpha=0.8)
            pe = on["per_episode"]
            ax.set(
                xlabel="episode return",
                ylabel="episodes (all trials)",
                title=f"{MODEL_NAMES[m]}: {pe['mean']:.1f} ± {pe['se']:.2f}",
                xlim=(edges[0], edges[-1]),
            )
        top = max(ax.get_ylim()[1] for ax in axes)
        for ax in axes:
            ax.set_ylim(0, top)
        fig.suptitle(f"{sres['title']}: online returns ({mres['primary_mode']} mode)")
        path = plot_dir / f"returns_{s}.png"
        _save_png(fig, path)
        names["returns"].append(path.name)
        path = plot_dir / f"risk_coverage_{s}.png"
        if _plot_risk_coverage(path, sres):
            names["risk_coverage"].append(path.name)
    return names


def _plot_risk_coverage(path: Path, sres: Mapping[str, Any]) -> bool:
    """One setting's risk-coverage curves (the error rate of the most confident fraction of the
    test decisions), mean over trials: per model the chosen calibrator's confidence (solid), the
    raw one (dashed) and the oracle's (dotted). False, and nothing written, where no model has
    curves."""
    curves: dict[str, dict[str, Any]] = {}
    colors: dict[str, str] = {}
    for m, mres in sres["models"].items():
        conf = mres["offline"].get("confidence") or {}
        c = conf.get("curves")
        if not c:
            continue
        cal, raw = f"{MODEL_NAMES[m]} calibrated", f"{MODEL_NAMES[m]} raw"
        cov = c["coverage"]
        curves[cal] = {"coverage": cov, "risk": c["calibrated"], "oracle_risk": c["oracle"],
                       "aurc": conf["aurc_calibrated"]["mean"]}  # fmt: skip
        curves[raw] = {"coverage": cov, "risk": c["raw"], "aurc": conf["aurc_raw"]["mean"]}
        colors[cal] = colors[raw] = _COLORS[m]
    if not curves:
        return False
    plot_risk_coverage(
        path,
        curves,
        title=f"{sres['title']}: risk-coverage, mean over trials (dotted: oracle)",
        dashed=[n for n in curves if n.endswith(" raw")],
        colors=colors,
        oracles=[n for n in curves if n.endswith(" calibrated")],
    )
    return True


# --------------------------------------------------------------------------- results.md
_BLOCK = re.compile(r"^<!-- block: (\w+) -->\n", re.MULTILINE)


@cache
def template_blocks() -> dict[str, Template]:
    """The named blocks of ``report.md``: the text after each ``<!-- block: name -->`` line up
    to the next one, without its final newline."""
    text = resources.files("kalmanbc.evaluation.reproduce").joinpath("report.md").read_text()
    parts = _BLOCK.split(text)
    # parts = [preamble, name1, text1, name2, text2, ...]
    return {
        name: Template(body[:-1] if body.endswith("\n") else body)
        for name, body in zip(parts[1::2], parts[2::2], strict=True)
    }


def _fill(block: str, **fields: Any) -> str:
    return template_blocks()[block].substitute({k: str(v) for k, v in fields.items()})


def _fmt(ms: Mapping[str, Any] | None, digits: int = 4) -> str:
    if ms is None or ms.get("mean") is None:
        return "n/a"
    return f"{ms['mean']:.{digits}f} ± {ms['se']:.{digits}f}"


def _fmt_reward(ms: Mapping[str, Any]) -> str:
    return f"{ms['mean']:.0f} ± {ms['se']:.0f}"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


#: what the headline figures say where a trial's evaluation recorded no calibrator selection
#: (an eval.json older than the calibrators): the deployed calibrator is then unknown, and the
#: temperature-scaled figure is not a stand-in for it
NOT_RECORDED = "not recorded"


def deployed_calibrator(mres: Mapping[str, Any]) -> tuple[str, Mapping[str, Any] | None]:
    """The calibrator a model deploys (the one chosen on each trial's validation split and
    written into its run as ``calibrator.json``), named, and its test ECE's mean ± SE over the
    trials; ``(NOT_RECORDED, None)`` where the evaluations recorded no selection."""
    conf = mres["offline"].get("confidence") or {}
    ece = conf.get("chosen_ece")
    if not conf.get("chosen") or not ece or ece.get("mean") is None:
        return NOT_RECORDED, None
    return chosen_label(conf["chosen"]), ece


def _table44_rows(st: Mapping[str, Any]) -> list[str]:
    rows = []
    for s in TABLE_44:
        if s not in st:
            continue
        thesis = (st[s].get("thesis") or {}).get("rows", {})
        for m, mres in st[s]["models"].items():
            th = thesis.get(m)
            on = mres["online"][mres["primary_mode"]]
            off = mres["offline"]
            calibrator, deployed = deployed_calibrator(mres)
            rows.append(
                _row(
                    [
                        st[s]["env_id"],
                        MODEL_NAMES[m],
                        f"{th['accuracy']:.4f} ± 00" if th else "n/a",
                        _fmt(off["raw"]["accuracy"]),
                        f"{th['ece']:.4f} ± 00" if th else "n/a",
                        _fmt(off["raw"]["ece"]),
                        _fmt(deployed) if deployed else NOT_RECORDED,
                        calibrator,
                        f"{th['cumulative_reward']:.0f}" if th else "n/a",
                        _fmt_reward(on["cumulative_reward"]),
                        f"{th['per_episode']:.2f} ± {th['per_episode_se']}" if th else "n/a",
                        _fmt(on["per_episode"], 2),
                    ]
                )
            )
    return rows


def _comparison_rows(st: Mapping[str, Any]) -> list[str]:
    rows = []
    for s in TABLE_44:
        if s not in st:
            continue
        thesis = (st[s].get("thesis") or {}).get("rows", {})
        for m, mres in st[s]["models"].items():
            th = thesis.get(m)
            if not th:
                continue
            on = mres["online"][mres["primary_mode"]]["per_episode"]["mean"]
            d_on = on - th["per_episode"]
            rows.append(
                _fill(
                    "comparison_row",
                    env_id=st[s]["env_id"],
                    model=MODEL_NAMES[m],
                    ours=f"{on:.2f}",
                    thesis=f"{th['per_episode']:.2f}",
                    delta=f"{'+' if d_on >= 0 else ''}{d_on:.2f}",
                    acc=f"{mres['offline']['raw']['accuracy']['mean']:.4f}",
                    thesis_acc=f"{th['accuracy']:.4f}",
                    ece=f"{mres['offline']['raw']['ece']['mean']:.4f}",
                    thesis_ece=f"{th['ece']:.4f}",
                )
            )
    return rows


def _ece_range(st: Mapping[str, Any]) -> str:
    """Our raw ECE range over the Table 4.4 rows, the deployed calibrators' (over the rows that
    recorded one) and the temperature-scaled one ('' if no row ran)."""
    raw, deployed, scaled, missing = [], [], [], 0
    for s in TABLE_44:
        for mres in st.get(s, {}).get("models", {}).values():
            raw.append(mres["offline"]["raw"]["ece"]["mean"])
            scaled.append(mres["offline"]["scaled"]["ece"]["mean"])
            ece = deployed_calibrator(mres)[1]
            if ece is None:
                missing += 1
            else:
                deployed.append(ece["mean"])
    if not raw:
        return ""
    if deployed:
        # the rows without a recorded calibrator are counted, not filled in from another one
        deployed_text = _fill(
            "ece_deployed",
            lo=f"{min(deployed):.4f}",
            hi=f"{max(deployed):.4f}",
            missing=_fill("ece_deployed_missing", n=missing) if missing else "",
        )
    else:
        deployed_text = _fill("ece_deployed_none")
    return _fill(
        "ece_range",
        raw_lo=f"{min(raw):.4f}",
        raw_hi=f"{max(raw):.4f}",
        deployed=deployed_text,
        scaled_lo=f"{min(scaled):.4f}",
        scaled_hi=f"{max(scaled):.4f}",
    )


def _experts(st: Mapping[str, Any]) -> str:
    parts = [
        _fill(
            "expert",
            mean_return=f"{st[s]['expert']['test']['mean_return']:.2f}",
            env_id=st[s]["env_id"],
        )
        for s in TABLE_44
        if s in st
    ]
    return " and ".join(parts) if parts else "n/a"


def _setting(sres: Mapping[str, Any]) -> str:
    ex = sres["expert"]
    rows = []
    for m, mres in sres["models"].items():
        off = mres["offline"]
        for mode, on in mres["online"].items():
            window = on["runner"]["window"]
            rows.append(
                _row(
                    [
                        MODEL_NAMES[m],
                        _fmt(off["raw"]["accuracy"]),
                        _fmt(off["raw"]["ece"]),
                        _fmt(off["scaled"]["ece"]),
                        _fmt(off["raw"]["nll"]),
                        _fmt(off["scaled"]["nll"]),
                        _fmt(off["raw"]["brier"]),
                        _fmt(off["raw"]["auroc"]),
                        _fmt(off["temperature"], 3),
                        _fmt(on["per_episode"], 2),
                        _fmt_reward(on["cumulative_reward"]),
                        f"{on['min_return']:.0f}",
                        mode + (f" (L={window})" if window else ""),
                    ]
                )
            )
    hparams = [
        _fill(
            "hyperparameters",
            model=MODEL_NAMES[m],
            policy_args=json.dumps(mres["policy_args"]),
            train=json.dumps(mres["train"]),
            best_epoch=_fmt(mres["training"]["best_epoch"], 1),
            epochs_run=_fmt(mres["training"]["epochs_run"], 1),
            train_s=_fmt(mres["training"]["wall_s"], 1),
            eval_s=_fmt(mres["eval_wall_s"], 1),
        )
        for m, mres in sres["models"].items()
    ]
    return _fill(
        "setting",
        title=sres["title"],
        env_id=sres["env_id"],
        wrappers=json.dumps(sres["wrappers"]),
        train_return=f"{ex['train']['mean_return']:.2f}",
        train_episodes=ex["train"]["episodes"],
        train_steps=ex["train"]["transitions"],
        test_return=f"{ex['test']['mean_return']:.2f}",
        seeds=json.dumps(sres["seeds"]),
        rows="\n".join(rows),
        hyperparameters="\n".join(hparams),
        notes=f"\n\n{sres['notes']}" if sres.get("notes") else "",
    )


def _target_rows(targets: list[Mapping[str, Any]]) -> list[str]:
    rows = []
    for t in targets:
        v = "n/a" if t["value"] is None else f"{t['value']:.4g}"
        b = "n/a" if t["bound"] is None else f"{t['bound']:.4g}"
        met = {True: "yes", False: "**no**", None: "not run"}[t["met"]]
        if t.get("decided") is False:
            met += " (within 2 SE)"
        rows.append(_row([t["target"], v, b, met]))
    return rows


def _sessions(sessions: list[Mapping[str, Any]]) -> str:
    if not sessions:
        return ""
    rows = []
    for ses in sessions:
        cells = []
        for stage in STAGES:
            v = ses.get("stages", {}).get(stage)
            failed = ", failed" if v and v.get("failed") else ""
            cells.append(
                "n/a"
                if v is None
                else f"{v['wall_s']:.1f} ({v['tasks_run']} / {v['tasks_skipped']}{failed})"
            )
        rows.append(
            _row(
                [
                    str(ses.get("started")),
                    str(ses.get("workers")),
                    f"{ses.get('wall_s', 0):.0f}",
                    *cells,
                ]
            )
        )
    columns = " | ".join(_fill("stage_column", stage=stage) for stage in STAGES)
    return (
        _fill(
            "sessions",
            stage_columns=columns,
            stage_rule="---|" * len(STAGES),
            session_rows="\n".join(rows),
        )
        + "\n"
    )


def _calibration(st: Mapping[str, Any]) -> str:
    """The calibration section (empty when no trial's evaluation reports calibrators)."""
    summaries = {
        s: {m: mres["offline"].get("confidence") for m, mres in sres["models"].items()}
        for s, sres in st.items()
    }
    titles = {s: sres["title"] for s, sres in st.items()}
    rows = calibrator_rows(summaries, titles, MODEL_NAMES)
    if not rows:
        return ""
    probes = probe_rows(summaries, titles, MODEL_NAMES) or ["| - | - | - |"]
    text = _fill("calibration", calibrator_rows="\n".join(rows), probe_rows="\n".join(probes))
    return text + "\n"


def render_markdown(results: Mapping[str, Any]) -> str:
    """results.md: Table 4.4 beside ours (where the run has a setting of the thesis's table),
    the full tables, the targets, timings and plots."""
    sc = results["scale"]
    st = results["settings"]
    plots = [
        _fill(
            "plot_line",
            kind=kind.replace("_", " "),
            links=", ".join(f"[{f}](plots/{f})" for f in files),
        )
        for kind, files in results.get("plots", {}).items()
    ]
    comp = results.get("stage_compute_s", {})
    table44 = _table44_rows(st)
    # Table 4.4 and its comparison only where the run has a setting of the thesis's table
    thesis = (
        _fill(
            "thesis_section",
            table44="\n".join(table44),
            comparison_rows="\n".join(_comparison_rows(st)),
            ece_range=_ece_range(st),
            experts=_experts(st),
        )
        + "\n\n"
        if table44
        else ""
    )
    text = _fill(
        "document",
        version=results["kalmanbc_version"],
        command=results.get("command") or "n/a",
        train_episodes=sc["train_episodes"],
        test_episodes=sc["test_episodes"],
        trials=sc["trials"],
        online_episodes=sc["online_episodes"],
        epochs_cap=_fill("epochs_cap", max_epochs=sc["max_epochs"]) if sc["max_epochs"] else "",
        thesis_section=thesis,
        settings="\n\n".join(_setting(sres) for sres in st.values()) + "\n",
        calibration=_calibration(st),
        targets="\n".join(_target_rows(results["targets"])),
        sessions=_sessions(results.get("timings", {}).get("sessions", [])),
        compute=", ".join(f"{k} {v:.0f} s" for k, v in comp.items()),
        plots="\n".join(plots),
    )
    return text + "\n"


def results_summary(results: Mapping[str, Any]) -> str:
    """A few lines for the terminal: each model's headline figures and the targets. The ECE
    beside the raw one is the deployed calibrator's, named (the temperature-scaled one is in
    results.md's detailed tables)."""
    lines = []
    for s, sres in results["settings"].items():
        for m, mres in sres["models"].items():
            on = mres["online"][mres["primary_mode"]]["per_episode"]
            calibrator, deployed = deployed_calibrator(mres)
            cal = (
                f"deployed {_fmt(deployed)} ({calibrator})"
                if deployed
                else f"deployed {NOT_RECORDED}"
            )
            lines.append(
                f"{s:<26} {MODEL_NAMES[m]:<5} acc {_fmt(mres['offline']['raw']['accuracy'])}  "
                f"ECE raw {_fmt(mres['offline']['raw']['ece'])}, {cal}  online {_fmt(on, 2)}"
            )
    met = sum(1 for t in results["targets"] if t["met"])
    run = sum(1 for t in results["targets"] if t["met"] is not None)
    lines.append(f"targets met: {met} of {run} that apply to this run")
    close = [t for t in results["targets"] if t.get("decided") is False]
    if close:
        lines.append(
            f"  {len(close)} of the {run} lie within 2 standard errors of their bound, too close "
            "for this run's trials to decide; another CPU may flip them (marked in results.md)"
        )
    return "\n".join(lines)
