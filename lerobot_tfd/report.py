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
from pathlib import Path
from typing import Any

LOSS_LINE = re.compile(r"step:\S+ smpl:\S+ .*?\bloss:([-\d.eE+naN]+)")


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
        (self.root / "report.md").write_text("\n".join(self.md))
        style = (
            "body{font-family:system-ui,sans-serif;max-width:980px;margin:2em auto;padding:0 1em;color:#222}"
            "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;font-size:14px}"
            "th{background:#f3f3f3}img{max-width:100%}pre{background:#f6f8fa;padding:10px;overflow-x:auto}"
            "figcaption{font-size:13px;color:#555}code{background:#f6f8fa}"
        )
        doc = (
            f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(self.html)}</body></html>"
        )
        (self.root / "report.html").write_text(doc)


def _inline(text: str) -> str:
    out = html.escape(text)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", out)


def write_report(cfg: Any, out: Path, steps: list[Any]) -> dict:
    """Write `report.md`, `report.html` and `report.json` for the demo in `out`; returns `report.json`'s dict."""
    from lerobot_tfd.demo import BUDGETS, EVAL_SEED

    budget = BUDGETS[cfg.budget]
    summary = json.loads((out / "finetune" / "train_summary.json").read_text())
    metrics = json.loads((out / "analysis" / "metrics.json").read_text())
    labels = ["base", "tfd"]
    success = {}
    for label in labels:
        info = json.loads((out / f"eval_{label}" / "eval_info.json").read_text())
        flags = eval_successes(info)
        k, n = sum(flags), len(flags)
        lo, hi = wilson_ci(k, n)
        success[label] = {"successes": k, "episodes": n, "rate": k / n if n else float("nan"), "ci95": [lo, hi],
                          "pc_success_lerobot": info["overall"]["pc_success"]}  # fmt: skip
    seconds = {}
    for step in steps:
        rec = out / "steps" / f"{step.name}.json"
        seconds[step.name] = json.loads(rec.read_text())["seconds"] if rec.exists() else None
    bc_curves = {
        label: bc_loss_curve(out / "logs" / f"bc_{label}.log", budget["bc"]["log_freq"]) for label in labels
    }
    curves = _plot_curves(out / "training_curves.png", summary["history"], bc_curves)
    analysis = {
        label: {
            "cam_mass": (e.get("cam_mass") or {}).get("mean"),
            "cam_mass_ci95": (e.get("cam_mass") or {}).get("ci95"),
            "uniform_floor": (e.get("cam_mass") or {}).get("floor"),
            "probe_balanced_accuracy": e["separability"]["probe_balanced_accuracy"],
            "probe_ci95": e["separability"]["probe_ci95"],
            "silhouette": e["separability"]["silhouette"],
            "silhouette_ci95": e["separability"]["silhouette_ci95"],
        }
        for label, e in metrics["encoders"].items()
    }
    val = summary.get("validation") or {}
    perception = {
        k: val.get(k)
        for k in ("oscc_accuracy", "pnr_error_exact_s", "pnr_error_official_s", "scod_ap", "scod_ap50")
    }
    headline = {
        "budget": cfg.budget,
        "task": cfg.task,
        "camera": cfg.camera,
        "seed": cfg.seed,
        "success": success,
        "perception": perception,
        "analysis": analysis,
        "seconds": seconds,
        "versions": versions(),
    }
    (out / "report.json").write_text(json.dumps(headline, indent=2))

    d = _Doc(out)
    title = "lerobot_tfd demo: Task Fusion Decoder fine-tuning, then a LeRobot policy on it"
    d.h(1, title)
    total = sum(v for v in seconds.values() if v)
    d.p(
        f"Budget `{cfg.budget}`, seed {cfg.seed}, task `{cfg.task}` (view `{cfg.camera}`); {total / 60:.1f} min of steps. "
        "An `r3m-resnet18` encoder was fine-tuned with the Task Fusion Decoder on "
        + (
            f"the FHO data in `{cfg.fho_root}`"
            if cfg.fho_root
            else "simulated human-object-interaction clips"
        )
        + "; behaviour-cloning policies (`tfd_bc`) were trained with LeRobot on the base and on the fine-tuned "
        "encoder from the same demonstrations and seed, and evaluated in LeRobot's eval loop on held-out seeds. "
        + (
            "The base encoder is the original R3M checkpoint given."
            if cfg.base_weights
            else "No pretrained weights exist on this machine, so the base is a **random-init** ResNet-18 and the "
            "fine-tuning starts from it: this compares 'TFD fine-tuned' with 'not trained', not with real R3M."
        )
    )
    d.h(2, "Success rates (lerobot-eval, held-out seeds)")
    rows = []
    for label in labels:
        s = success[label]
        rows.append([f"tfd_bc on {label}", f"{s['successes']} / {s['episodes']}", _fmt(s["rate"]),
                     f"[{_fmt(s['ci95'][0])}, {_fmt(s['ci95'][1])}]"])  # fmt: skip
    d.table(["policy", "successes", "success rate", "95% CI (Wilson)"], rows)
    d.p(
        f"Environment seeds from {EVAL_SEED + cfg.seed} (demonstrations use seeds from {cfg.seed}); success is MetaWorld's at the final step of each "
        "episode (R3M's protocol, `tfd_metaworld`)."
    )
    d.h(2, "Perception of the fine-tuned model (simulated validation clips)")
    d.table(
        ["OSCC accuracy", "PNR error (s, frames sampled)", "PNR error (s, Ego4D mapping)", "SCOD AP", "SCOD AP50"],
        [[_fmt(perception["oscc_accuracy"]), _fmt(perception["pnr_error_exact_s"]),
          _fmt(perception["pnr_error_official_s"]), _fmt(perception["scod_ap"]), _fmt(perception["scod_ap50"])]],
    )  # fmt: skip
    d.p(f"Uncertainty weights at the end (sigma): {', '.join(f'{k} {v:.3f}' for k, v in summary['sigmas'].items())}; "
        f"training data: {summary['train_counts']}.")  # fmt: skip
    d.h(2, "Training curves")
    d.image(curves, "Left: fusion fine-tuning losses; right: tfd_bc training loss (log scale).")
    d.h(2, "Representation analysis (held-out simulated episodes)")
    arows = []
    for label, a in analysis.items():
        mass = (
            "--"
            if a["cam_mass"] is None
            else f"{a['cam_mass']:.3f} [{a['cam_mass_ci95'][0]:.3f}, {a['cam_mass_ci95'][1]:.3f}]"
        )
        arows.append([label, mass, _fmt(a["uniform_floor"]),
                      f"{a['probe_balanced_accuracy']:.3f} [{a['probe_ci95'][0]:.3f}, {a['probe_ci95'][1]:.3f}]",
                      f"{a['silhouette']:.3f} [{a['silhouette_ci95'][0]:.3f}, {a['silhouette_ci95'][1]:.3f}]"])  # fmt: skip
    d.table(
        [
            "encoder",
            "CAM mass in boxes [95% CI]",
            "uniform floor",
            "before/after probe [95% CI]",
            "silhouette [95% CI]",
        ],
        arows,
    )
    d.p(f"{metrics['frames']['frames']} frames of {metrics['frames']['episodes']} episodes: {metrics['source']}. "
        f"CAM: {metrics['cam']['method']} of the embedding's `{metrics['cam']['target']}` at "
        f"{', '.join(sorted(set(metrics['cam']['layers'].values())))}.")  # fmt: skip
    for name, caption in (("gradcam.png", "Grad-CAM: original, base, fine-tuned (after the state change)."),
                          ("tsne.png", "t-SNE of per-frame embeddings, before / after the state change.")):  # fmt: skip
        if (out / "analysis" / name).exists():
            d.image(out / "analysis" / name, caption)
    d.h(2, "What ran, and how to reproduce or scale it up")
    d.table(
        ["step", "seconds", "log"],
        [[s.name, _fmt(seconds.get(s.name), 0), f"`logs/{s.name}.log`"] for s in steps],
    )
    d.code("\n\n".join(f"# {s.name}: {s.title}\n{s.command()}" for s in steps))
    d.p(
        "Scale up: real Ego4D FHO (annotations + `full_scale/` or `clips/`), the paper's budget, GPUs, the Hub:"
    )
    d.code(
        "# the whole pipeline at paper scale on real Ego4D FHO\n"
        "lerobot-tfd-demo --budget=full --fho_root=/data/ego4d/v2 --output_dir=outputs/tfd_full\n\n"
        "# fusion fine-tuning on several GPUs\n"
        "accelerate launch --num_processes=4 -m lerobot_tfd.train --encoder=r3m-resnet50 \\\n"
        "    --encoder_weights=~/.r3m/r3m_50/model.pt --data.root=/data/ego4d/v2 --steps=20000 --batch_size=16 \\\n"
        "    --output_dir=outputs/tfd_r3m50 --push_to_hub=true --repo_id=<user>/tfd-r3m50\n\n"
        "# the policy on the Hub encoder, trained and pushed by LeRobot\n"
        "lerobot-train --policy.type=tfd_bc --policy.encoder=<user>/tfd-r3m50 --dataset.repo_id=<user>/<demos> \\\n"
        "    --steps=20000 --policy.push_to_hub=true --policy.repo_id=<user>/tfd_bc_drawer\n\n"
        "# the paper's benchmark table\n"
        "lerobot-tfd-benchmark --encoders='[r3m-resnet50, <user>/tfd-r3m50]' --suite=metaworld --seeds='[0,1,2]'"
    )
    d.h(2, "Versions")
    d.table(["component", "version"], [[k, v] for k, v in headline["versions"].items()])
    d.write(title)
    return headline
