"""The identification report figure, after the paper's Fig. 4: measured against reconstructed torque
over the 720-deg cycle at held-out points, with the mean, inertia and combustion parts, plus where on the
speed x pedal grid the held-out error lies."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rt_worker.etp.validate import reconstruct  # noqa: E402


def _pick(points, metrics, n):
    """The worst held-out point, then the lowest and highest speed, then the rest by NRMSE."""
    order = sorted(range(len(metrics)), key=lambda i: -metrics[i]["nrmse"])
    chosen = [order[0]]
    for i in (min(range(len(points)), key=lambda i: points[i].speed_rpm),
              max(range(len(points)), key=lambda i: points[i].speed_rpm), *order):
        if i not in chosen:
            chosen.append(i)
    return chosen[:n]


def _cycle_panel(ax, maps, p, m):
    parts = reconstruct(maps, p)
    deg = np.arange(p.measured.size) * 720.0 / p.measured.size
    ax.plot(deg, p.measured, "k", lw=1.6, label="measured (cycle mean)")
    ax.plot(deg, parts["total"], "r--", lw=1.2, label="reconstructed")
    ax.plot(deg, parts["mean"], color="0.5", lw=0.9, label="mean")
    ax.plot(deg, parts["inertia"], "b", lw=0.8, label="inertia")
    ax.plot(deg, parts["combustion"], "g", lw=0.8, label="combustion")
    mis = f", cyl {p.misfire_cylinder} misfiring" if p.misfire_cylinder else ""
    ax.set_title(f"{p.speed_rpm:.0f} rpm, pedal {p.pedal:.2f}{mis}: NRMSE {100 * m['nrmse']:.1f} %", fontsize=9)
    ax.set_xlim(0, 720)
    ax.set_xticks(range(0, 721, 180))
    ax.set_xlabel("crank angle [deg] (0 = cyl 1 firing TDC)")
    ax.set_ylabel("torque [N m]")
    ax.grid(alpha=0.3)


def plot_report(result, path) -> None:
    held = [p for p in result.points if p.role == "validate" and p.misfire_cylinder == 0]
    mis = [p for p in result.points if p.role == "validate" and p.misfire_cylinder > 0]
    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    flat = axes.ravel()
    panels = _pick(held, result.held_out, 4) if held else []
    for ax, i in zip(flat[:4], panels, strict=False):
        _cycle_panel(ax, result.maps, held[i], result.held_out[i])
    if mis:
        _cycle_panel(flat[4], result.maps, mis[0], result.misfire_held_out[0])
    flat[0].legend(fontsize=7, loc="upper right")
    ax = flat[5]
    fit = [p for p in result.points if p.role == "fit" and p.misfire_cylinder == 0]
    ax.scatter([p.speed_rpm for p in fit], [p.pedal for p in fit], s=12, c="0.6", marker="s", label="fit grid")
    if held:
        sc = ax.scatter([p.speed_rpm for p in held], [p.pedal for p in held], s=70,
                        c=[100 * m["nrmse"] for m in result.held_out], cmap="viridis", edgecolors="k",
                        label="held out")
        fig.colorbar(sc, ax=ax, label="held-out NRMSE [%]")
    ax.set_xlabel("engine speed [rpm]")
    ax.set_ylabel("pedal [-]")
    ax.set_title(f"{result.fit_summary['n_basis']} basis maps; held-out NRMSE max "
                 f"{100 * max([m['nrmse'] for m in result.held_out], default=0):.1f} %", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    for ax in flat[len(panels):4]:
        ax.axis("off")
    if not mis:
        flat[4].axis("off")
    fig.suptitle("ETP identification: measured vs map-based reconstruction at points not used for the maps")
    fig.tight_layout()
    fig.savefig(path, dpi=80, format="png")
    plt.close(fig)
