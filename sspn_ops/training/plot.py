"""The loss-curve figure of a training run (matplotlib, imported lazily)."""

from __future__ import annotations

from pathlib import Path


def plot_curves(history: dict, path: Path, *, title: str = "") -> Path:
    """Training loss per step (log scale) and, when there are evaluations, RMSE and δ1.05 per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    evals = history.get("evals", [])
    fig, axes = plt.subplots(1, 2 if evals else 1, figsize=(11 if evals else 6, 4), squeeze=False)
    ax = axes[0, 0]
    steps = [r["step"] for r in history["steps"]]
    ax.plot(steps, [r["loss"] for r in history["steps"]], lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("multi-scale L1 loss (m)")
    ax.set_title(title)
    if evals:
        ax = axes[0, 1]
        ep = [e["epoch"] for e in evals]
        ax.plot(ep, [e["rmse"] for e in evals], "o-", label="RMSE (m)")
        ax.set_xlabel("epoch")
        ax.set_ylabel("RMSE (m)")
        twin = ax.twinx()
        twin.plot(ep, [e["d105"] for e in evals], "s--", color="tab:orange", label="δ1.05 (%)")
        twin.set_ylabel("δ1.05 (%)")
        ax.set_title("evaluation")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)
