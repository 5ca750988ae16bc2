"""Thesis-style figures of a run (optional: needs the ``plot`` extra, matplotlib).

matplotlib is imported inside :func:`plot_result` only, with the non-interactive Agg backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_result"]


def plot_result(result, out_dir, prefix: str = "") -> list[Path]:
    """Write ``xy.png`` (path against reference), ``axes.png`` (x, y, z, ψ responses) and
    ``rotors.png`` (rotor speeds; ω1, ω3 drawn positive and ω2, ω4 negative, the spin
    directions, docs/model.md §1) into ``out_dir``.

    Parameters
    ----------
    result : SimResult
    out_dir : str or Path
        Created if missing.
    prefix : str
        File-name prefix.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    RuntimeError
        matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("plotting needs matplotlib: pip install 'spider-hil[plot]'") from exc
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t, x, ref = result.t, result.x, result.ref
    files = []

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(ref[:, 1], ref[:, 0], "k--", lw=1, label="reference")
    ax.plot(x[:, 1], x[:, 0], "C0", lw=1.2, label="drone")
    ax.set_xlabel("y east (m)")
    ax.set_ylabel("x north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title("xy path")
    files.append(out / f"{prefix}xy.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axs = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    names = ("x (m)", "y (m)", "altitude −z (m)", "yaw (rad)")
    yaw_err = np.mod(x[:, 5] - ref[:, 3] + np.pi, 2 * np.pi) - np.pi
    series = ((x[:, 0], ref[:, 0]), (x[:, 1], ref[:, 1]), (-x[:, 2], -ref[:, 2]),
              (ref[:, 3] + yaw_err, ref[:, 3]))
    for a, name, (y, r) in zip(axs, names, series, strict=True):
        a.plot(t, r, "k--", lw=1, label="reference")
        a.plot(t, y, "C0", lw=1.2, label="drone")
        a.set_ylabel(name)
        a.grid(alpha=0.3)
    axs[0].legend(loc="upper right")
    axs[-1].set_xlabel("t (s)")
    files.append(out / f"{prefix}axes.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    w = np.sqrt(np.maximum(result.u, 0.0)) * np.array([1.0, -1.0, 1.0, -1.0])
    for j in range(4):
        ax.plot(t, w[:, j], lw=1, label=f"ω{j + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("rotor speed (rad/s)")
    ax.legend(ncol=4)
    ax.grid(alpha=0.3)
    files.append(out / f"{prefix}rotors.png")
    fig.savefig(files[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return files
