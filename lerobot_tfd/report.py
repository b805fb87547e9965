"""The demo's report: `report.md`, a self-contained `report.html` (images inlined) and `report.json`.

Every number in the report is read from the files the steps wrote (`finetune/train_summary.json`,
`eval_*/eval_info.json`, `analysis/metrics.json`, the step logs); `report.json` gathers them so that a test
(or a reader) can check the report against its sources.
"""

from __future__ import annotations

import base64
import html
import importlib.metadata
import json
import math
import platform
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot_tfd.envs.metaworld_sim import MAX_EPISODE_STEPS
from lerobot_tfd.rundir import atomic_write_json, atomic_write_text

LOSS_LINE = re.compile(r"step:\S+ smpl:\S+ .*?\bloss:([-\d.eE+naN]+)")


def eval_episode_length(budget: dict) -> int | None:
    """A demo budget's evaluation episode length: its `episode_length`, else the demonstrations' `max_steps`
    (None: the env's own 500)."""
    return budget["eval"].get("episode_length") or budget["record"].get("max_steps")


def wilson_ci(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of a success rate (sound at 0 / n and n / n, unlike the normal one)."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def eval_successes(eval_info: dict) -> list[bool]:
    """Per-episode successes of a `lerobot-eval` `eval_info.json`, over its tasks."""
    out: list[bool] = []
    for task in eval_info["per_task"]:
        out += [bool(s) for s in task["metrics"]["successes"]]
    return out


def bc_loss_curve(log_path: Path, log_freq: int) -> list[tuple[int, float]]:
    """(step, loss) from `lerobot-train`'s log lines (one every `log_freq` steps, in order)."""
    if not log_path.exists():
        return []
    losses = [float(m.group(1)) for m in LOSS_LINE.finditer(log_path.read_text(errors="replace"))]
    return [((i + 1) * log_freq, loss) for i, loss in enumerate(losses)]


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in ("lerobot_policy_tfd", "lerobot", "torch", "torchvision", "mujoco", "metaworld", "gymnasium"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    try:
        import torch

        out["device"] = (
            torch.cuda.get_device_name(0)
            if torch.cuda.is_available()
            else f"cpu ({torch.get_num_threads()} threads)"
        )
    except Exception:  # noqa: BLE001 -- a report must not fail on a probe
        out["device"] = "unknown"
    return out


def _plot_curves(path: Path, history: list[dict], bc: dict[str, list[tuple[int, float]]]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    ax = axes[0]
    for key in ("loss", "oscc", "pnr", "scod"):
        pts = [(h["step"], h[key]) for h in history if key in h]
        if pts:
            ax.plot(
                *zip(*pts, strict=True), marker="o", ms=3, label=key if key != "loss" else "weighted total"
            )
    ax.set_title("fusion fine-tuning (lerobot-tfd-train)", fontsize=9)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7)
    ax = axes[1]
    for label, pts in bc.items():
        if pts:
            ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=f"tfd_bc on {label}")
    ax.set_title("behaviour cloning (lerobot-train --policy.type=tfd_bc)", fontsize=9)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "--"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


class _Doc:
    """A report written twice: Markdown (images linked) and HTML (images inlined as data URIs)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.md: list[str] = []
        self.html: list[str] = []

    def h(self, level: int, text: str) -> None:
        self.md.append(f"{'#' * level} {text}\n")
        self.html.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def p(self, text: str) -> None:
        self.md.append(text + "\n")
        self.html.append(f"<p>{_inline(text)}</p>")

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.md.append("| " + " | ".join(header) + " |")
        self.md.append("|" + "---|" * len(header))
        self.md += ["| " + " | ".join(r) + " |" for r in rows]
        self.md.append("")
        head = "".join(f"<th>{_inline(c)}</th>" for c in header)
        body = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows)
        self.html.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")

    def image(self, path: Path, caption: str) -> None:
        rel = path.relative_to(self.root).as_posix()
        self.md.append(f"![{caption}]({rel})\n\n*{caption}*\n")
        data = base64.b64encode(path.read_bytes()).decode()
        self.html.append(
            f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_inline(caption)}</figcaption></figure>"
        )

    def code(self, text: str) -> None:
        self.md.append(f"```bash\n{text}\n```\n")
        self.html.append(f"<pre><code>{html.escape(text)}</code></pre>")

    def write(self, title: str) -> None:
        atomic_write_text(self.root / "report.md", "\n".join(self.md))
        style = (
            "body{font-family:system-ui,sans-serif;max-width:980px;margin:2em auto;padding:0 1em;color:#222}"
            "table{border-collapse:collapse;margin:1em 0}"
            "td,th{border:1px solid #ccc;padding:4px 8px;font-size:14px}"
            "th{background:#f3f3f3}img{max-width:100%}pre{background:#f6f8fa;padding:10px;overflow-x:auto}"
            "figcaption{font-size:13px;color:#555}code{background:#f6f8fa}"
        )
        doc = (
            f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(self.html)}</body></html>"
        )
        atomic_write_text(self.root / "report.html", doc)


def _inline(text: str) -> str:
    out = html.escape(text)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", out)


# ---------------------------------------------------------------------------------------------- the numbers
LABELS = ("base", "tfd")  # the demo's two policies / encoders

# The budget search the demo's fine-tuning is read against (its validation at the end; tested against the
# committed `eval_val.json`): fusion fine-tuning of the ImageNet EfficientNet-Lite0 at 112 px on simulated
# clips of six tasks, where SCOD and PNR were still improving when the schedule ended.
BUDGET_SEARCH = {
    "results": "benchmarks/results/tfd_budget_2026-12-24",
    "steps": 1500,
    "batch_size": 8,
    "oscc_accuracy": 1.0,
    "pnr_error_official_s": 0.150,
    "scod_ap50": 0.223,
}


@dataclass
class Sources:
    """The files the demo's steps wrote, read once: `demo.json` (settings, budget as used, eval seed, the
    steps' titles and commands), the fine-tuning summary, the analysis metrics and each `eval_info.json`."""

    out: Path
    demo: dict
    summary: dict
    metrics: dict
    eval_info: dict[str, dict]
    policy_configs: dict[str, dict]

    @classmethod
    def read(cls, out: Path) -> Sources:
        def load(rel: str) -> dict:
            return json.loads((out / rel).read_text())

        return cls(
            out,
            load("demo.json"),
            load("finetune/train_summary.json"),
            load("analysis/metrics.json"),
            {label: load(f"eval_{label}/eval_info.json") for label in LABELS},
            {label: load(f"bc_{label}/checkpoints/last/pretrained_model/config.json") for label in LABELS},
        )

    @property
    def settings(self) -> dict:
        return self.demo["settings"]


def success_rates(info: dict) -> dict:
    """Successes, episodes, rate and Wilson 95 % interval of one `eval_info.json` (and LeRobot's own %)."""
    flags = eval_successes(info)
    k, n = sum(flags), len(flags)
    lo, hi = wilson_ci(k, n)
    return {
        "successes": k,
        "episodes": n,
        "rate": k / n if n else float("nan"),
        "ci95": [lo, hi],
        "pc_success_lerobot": info["overall"]["pc_success"],
    }


def analysis_numbers(entry: dict) -> dict:
    """One encoder's CAM mass and separability (with intervals) from the analysis' `metrics.json`."""
    mass, sep = entry.get("cam_mass") or {}, entry["separability"]
    return {
        "cam_mass": mass.get("mean"),
        "cam_mass_ci95": mass.get("ci95"),
        "uniform_floor": mass.get("floor"),
        "probe_balanced_accuracy": sep["probe_balanced_accuracy"],
        "probe_ci95": sep["probe_ci95"],
        "silhouette": sep["silhouette"],
        "silhouette_ci95": sep["silhouette_ci95"],
    }


def encoder_origin(policy_config: dict) -> dict:
    """Which weights a policy's encoder started from, read from the saved policy's `resolved_encoder`."""
    enc = policy_config.get("resolved_encoder") or {}
    fine = enc.get("fine_tuning") or {}
    return {
        "backbone": enc.get("backbone"),
        "image_size": enc.get("image_size"),
        "source_checkpoint": enc.get("source_checkpoint"),
        "tfd_fine_tuned": bool(fine),
        "tfd_tasks": fine.get("tasks"),
        "tfd_steps": fine.get("steps"),
        "tfd_base_encoder": fine.get("base_encoder"),
    }


def describe_origin(origin: dict) -> str:
    source = origin["source_checkpoint"]
    weights = f"the weights of `{Path(source).name}`" if source else "a random initialisation"
    text = f"`{origin['backbone']}` at {origin['image_size']} px, from {weights}"
    if origin["tfd_fine_tuned"]:
        text += (
            f", then fine-tuned with the Task Fusion Decoder (tasks `{origin['tfd_tasks']}`, "
            f"{origin['tfd_steps']} steps)"
        )
    return text


def step_seconds(out: Path, names: list[str]) -> dict[str, float | None]:
    """Each step's duration from `steps/<step>.json` (None for a step that has no record)."""
    seconds = {}
    for name in names:
        rec = out / "steps" / f"{name}.json"
        seconds[name] = json.loads(rec.read_text())["seconds"] if rec.exists() else None
    return seconds


def paired(src: Sources) -> tuple[dict, dict[str, dict]]:
    """The paired comparison tfd - base on the episodes both policies ran on the same env seeds (refused for
    policies trained for other tasks, views or action sizes, and for unpaired episodes), and each policy's
    per-episode outcomes ({env seed: success})."""
    from lerobot_tfd.comparison import check_comparable, compare, lerobot_eval_outcomes

    check_comparable("base", src.policy_configs["base"], "tfd", src.policy_configs["tfd"])
    outcomes = {label: lerobot_eval_outcomes(src.eval_info[label], src.demo["eval_seed"]) for label in LABELS}
    comparison = compare("base", "tfd", [(outcomes["base"], outcomes["tfd"])])
    return comparison.to_json(), {label: {str(k): v for k, v in o.items()} for label, o in outcomes.items()}


def gather(src: Sources) -> dict:
    """`report.json`'s dict: every number of the report, read from the files the steps wrote."""
    val = src.summary.get("validation") or {}
    difference, episodes = paired(src)
    perception_keys = ("oscc_accuracy", "pnr_error_exact_s", "pnr_error_official_s", "scod_ap", "scod_ap50")
    return {
        "budget": src.settings["budget"],
        "task": src.settings["task"],
        "camera": src.settings["camera"],
        "seed": src.settings["seed"],
        "success": {label: success_rates(src.eval_info[label]) for label in LABELS},
        "paired": difference,
        "episodes": episodes,
        "encoders": {label: encoder_origin(src.policy_configs[label]) for label in LABELS},
        "perception": {k: val.get(k) for k in perception_keys},
        "analysis": {label: analysis_numbers(e) for label, e in src.metrics["encoders"].items()},
        "seconds": step_seconds(src.out, [s["name"] for s in src.demo["steps"]]),
        "versions": versions(),
    }


def write_report(out: Path) -> dict:
    """Write `report.json`, `report.md` and `report.html` of the demo in `out`; returns the report's dict."""
    src = Sources.read(out)
    headline = gather(src)
    atomic_write_json(out / "report.json", headline)
    render(src, headline)
    return headline


# ---------------------------------------------------------------------------------------------- the document
TITLE = "lerobot_tfd demo: Task Fusion Decoder fine-tuning, then a LeRobot policy on it"


def render(src: Sources, headline: dict) -> None:
    """`report.md` and `report.html` of the numbers `headline` (`gather`'s) and the figures of the steps."""
    d = _Doc(src.out)
    d.h(1, TITLE)
    _headline(d, headline)
    _intro(d, src.settings, headline)
    _success_section(d, src, headline)
    _perception_section(d, src.summary, headline["perception"], _finetune_batch(src.out))
    _curves_section(d, src)
    _analysis_section(d, src, headline["analysis"])
    _reproduce_section(d, src.demo["steps"], headline["seconds"])
    d.h(2, "Versions")
    d.table(["component", "version"], [[k, v] for k, v in headline["versions"].items()])
    d.write(TITLE)


def _headline(d: _Doc, headline: dict) -> None:
    p, s = headline["paired"], headline["success"]
    lo, hi = p["ci95"]
    d.p(
        f"**Headline -- does TFD fine-tuning help this policy?** Success {_fmt(s['tfd']['rate'])} (TFD) vs "
        f"{_fmt(s['base']['rate'])} (base) on the same {p['episodes']} start states: paired difference "
        f"**{100 * p['diff']:+.1f} points, 95 % interval [{100 * lo:+.1f}, {100 * hi:+.1f}]** "
        f"({p['method']}; exact McNemar p = {p['mcnemar']['p_value']:.3g}, {p['mcnemar']['b_only']} episodes "
        f"only TFD solved, {p['mcnemar']['a_only']} only the base). {p['sentence']}"
        + (
            " One training seed and one task: this is a small-sample check, not the paper's claim; "
            "`scripts/paper_claim.sh` measures that with power."
            if p["seeds"] == 1
            else ""
        )
    )


def _intro(d: _Doc, cfg: dict, headline: dict) -> None:
    total = sum(v for v in headline["seconds"].values() if v)
    data = (
        f"the FHO data in `{cfg['fho_root']}`"
        if cfg["fho_root"]
        else "simulated human-object-interaction clips"
    )
    base, tfd = headline["encoders"]["base"], headline["encoders"]["tfd"]
    caveat = (
        ""
        if base["source_checkpoint"]
        else " The base has **no pretrained weights** (a random initialisation): this compares 'TFD "
        "fine-tuned' with 'not trained', not a pretrained encoder with its TFD fine-tuning."
    )
    d.p(
        f"Budget `{cfg['budget']}`, seed {cfg['seed']}, task `{cfg['task']}` (view `{cfg['camera']}`); "
        f"{total / 60:.1f} min of steps. The base encoder was fine-tuned with the Task Fusion Decoder on "
        f"{data}; behaviour-cloning policies (`tfd_bc`) were trained with LeRobot on the base and on the "
        "fine-tuned encoder from the same demonstrations and seed, and evaluated in LeRobot's eval loop on "
        f"held-out seeds.{caveat}"
    )
    d.p(
        f"**Base policy's encoder:** {describe_origin(base)}. **TFD policy's encoder:** "
        f"{describe_origin(tfd)}."
    )


def _success_section(d: _Doc, src: Sources, headline: dict) -> None:
    d.h(2, "Success rates (lerobot-eval, held-out seeds)")
    rows = []
    for label in LABELS:
        s = headline["success"][label]
        ci = f"[{_fmt(s['ci95'][0])}, {_fmt(s['ci95'][1])}]"
        rows.append([f"tfd_bc on {label}", f"{s['successes']} / {s['episodes']}", _fmt(s["rate"]), ci])
    p = headline["paired"]
    discordant = f"{p['mcnemar']['b_only']} vs {p['mcnemar']['a_only']} discordant"
    ci = f"[{100 * p['ci95'][0]:+.1f}, {100 * p['ci95'][1]:+.1f}] (paired bootstrap)"
    rows.append(["tfd - base (paired)", discordant, f"{100 * p['diff']:+.1f} points", ci])
    d.table(
        ["policy", "successes", "success rate", "95% CI (Wilson; paired bootstrap for the difference)"], rows
    )
    length = eval_episode_length(src.demo["budget"]) or MAX_EPISODE_STEPS
    shortened = (
        ""
        if length == MAX_EPISODE_STEPS
        else f", shortened from MetaWorld's {MAX_EPISODE_STEPS} by the budget"
    )
    d.p(
        f"Both policies ran on the same start states: environment seeds {src.demo['eval_seed']}.. "
        f"(demonstrations use seeds from {src.settings['seed']}); success is MetaWorld's at the final step "
        f"of each {length}-step episode (R3M's protocol{shortened}, `tfd_metaworld`). Per-episode outcomes "
        "are in `report.json` (`episodes`)."
    )


def _finetune_batch(out: Path) -> int | None:
    """The fine-tuning's batch size, from its run's `train_config.json` (None when that is not there)."""
    path = out / "finetune" / "train_config.json"
    return json.loads(path.read_text()).get("batch_size") if path.is_file() else None


def _perception_section(d: _Doc, summary: dict, perception: dict, batch_size: int | None = None) -> None:
    d.h(2, "Perception of the fine-tuned model (simulated validation clips)")
    keys = ("oscc_accuracy", "pnr_error_exact_s", "pnr_error_official_s", "scod_ap", "scod_ap50")
    compared = dict(summary.get("validation_baselines") or {})
    intervals = compared.pop("intervals", {})

    def cell(name: str, values: dict, k: str) -> str:
        if k not in values:
            return ""
        ci = intervals.get(name, {}).get(k, {}).get("ci95")
        return _fmt(values[k]) + (f" [{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else "")

    rows = [["fine-tuned model", *(cell("model", perception, k) for k in keys)]]
    # what a model that ignores the frames scores on the same clips (fitted on the training annotations)
    for name, values in compared.items():
        rows.append([f"baseline: {name}", *(cell(name, values, k) for k in keys)])
    d.table(
        [
            "",
            "OSCC accuracy",
            "PNR error (s, frames sampled)",
            "PNR error (s, Ego4D mapping)",
            "SCOD AP",
            "SCOD AP50",
        ],
        rows,
    )
    d.p(
        "Baselines: the training split's majority OSCC class; its mean keyframe position and the centre "
        "frame (PNR); its per-class mean box (SCOD). In brackets: 95 % bootstrap intervals over the clips "
        "(SCOD: frames); `lerobot-tfd-eval-fho` adds the frozen-base decoder and the paired differences."
    )
    b = BUDGET_SEARCH
    seen = f" at batch {batch_size} ({summary.get('steps', 0) * batch_size} clips)" if batch_size else ""
    d.p(
        f"How far from the plateau: this demo fine-tuned for {summary.get('steps')} steps{seen} to fit its "
        f"time budget. The budget search ({b['results']}: {b['steps']} steps at batch {b['batch_size']}, "
        f"{b['steps'] * b['batch_size']} clips, on clips of six tasks) reached OSCC "
        f"{b['oscc_accuracy']:.3f}, PNR error {b['pnr_error_official_s']:.3f} s and SCOD AP50 "
        f"{b['scod_ap50']:.3f} on its validation clips, and even there PNR and SCOD had not flattened: "
        "this demo's encoder is short of the plateau by at least that much (its clips differ, so the numbers "
        "compare only roughly)."
    )
    sigmas = ", ".join(f"{k} {v:.3f}" for k, v in summary["sigmas"].items())
    d.p(f"Uncertainty weights at the end (sigma): {sigmas}; training data: {summary['train_counts']}.")


def _curves_section(d: _Doc, src: Sources) -> None:
    log_freq = src.demo["budget"]["bc"]["log_freq"]
    bc = {label: bc_loss_curve(src.out / "logs" / f"bc_{label}.log", log_freq) for label in LABELS}
    curves = _plot_curves(src.out / "training_curves.png", src.summary["history"], bc)
    d.h(2, "Training curves")
    d.image(curves, "Left: fusion fine-tuning losses; right: tfd_bc training loss (log scale).")


def _with_ci(value: float, ci: list[float]) -> str:
    return f"{value:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"


def _analysis_section(d: _Doc, src: Sources, analysis: dict) -> None:
    d.h(2, "Representation analysis (held-out simulated episodes)")
    rows = []
    for label, a in analysis.items():
        mass = "--" if a["cam_mass"] is None else _with_ci(a["cam_mass"], a["cam_mass_ci95"])
        probe = _with_ci(a["probe_balanced_accuracy"], a["probe_ci95"])
        silhouette = _with_ci(a["silhouette"], a["silhouette_ci95"])
        rows.append([label, mass, _fmt(a["uniform_floor"]), probe, silhouette])
    header = [
        "encoder",
        "CAM mass in boxes [95% CI]",
        "uniform floor",
        "before/after probe [95% CI]",
        "silhouette [95% CI]",
    ]
    d.table(header, rows)
    m = src.metrics
    d.p(
        f"{m['frames']['frames']} frames of {m['frames']['episodes']} episodes: {m['source']}. CAM: "
        f"{m['cam']['method']} of the embedding's `{m['cam']['target']}` at "
        f"{', '.join(sorted(set(m['cam']['layers'].values())))}."
    )
    for name, caption in (
        ("gradcam.png", "Grad-CAM: original, base, fine-tuned (after the state change)."),
        ("tsne.png", "t-SNE of per-frame embeddings, before / after the state change."),
    ):
        if (src.out / "analysis" / name).exists():
            d.image(src.out / "analysis" / name, caption)


SCALE_UP = (
    "# the whole pipeline at paper scale on real Ego4D FHO\n"
    "lerobot-tfd-demo --budget=full --fho_root=/data/ego4d/v2 --output_dir=outputs/tfd_full\n\n"
    "# fusion fine-tuning on several GPUs\n"
    "accelerate launch --num_processes=4 -m lerobot_tfd.train --encoder=r3m-resnet50 \\\n"
    "    --encoder_weights=~/.r3m/r3m_50/model.pt --data.root=/data/ego4d/v2 --steps=20000 "
    "--batch_size=16 \\\n"
    "    --output_dir=outputs/tfd_r3m50 --push_to_hub=true --repo_id=<user>/tfd-r3m50\n\n"
    "# the policy on the Hub encoder, trained and pushed by LeRobot\n"
    "lerobot-train --policy.type=tfd_bc --policy.encoder=<user>/tfd-r3m50 "
    "--dataset.repo_id=<user>/<demos> \\\n"
    "    --steps=20000 --policy.push_to_hub=true --policy.repo_id=<user>/tfd_bc_drawer\n\n"
    "# the paper's benchmark table\n"
    "lerobot-tfd-benchmark --encoders='[r3m-resnet50, <user>/tfd-r3m50]' --suite=metaworld "
    "--seeds='[0,1,2]'"
)


def _reproduce_section(d: _Doc, steps: list[dict], seconds: dict) -> None:
    d.h(2, "What ran, and how to reproduce or scale it up")
    d.table(
        ["step", "seconds", "log"],
        [[s["name"], _fmt(seconds.get(s["name"]), 0), f"`logs/{s['name']}.log`"] for s in steps],
    )
    d.code("\n\n".join(f"# {s['name']}: {s['title']}\n{s['command']}" for s in steps))
    d.p(
        "Scale up: real Ego4D FHO (annotations + `full_scale/` or `clips/`), the paper's budget, "
        "GPUs, the Hub:"
    )
    d.code(SCALE_UP)
