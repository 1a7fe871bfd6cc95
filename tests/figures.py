"""Helpers shared by the picture tests: the matplotlib figures a function saves."""

from __future__ import annotations

import matplotlib
import matplotlib.figure


def captured_figures(monkeypatch) -> list:
    """Figures as they are saved (savefig still writes the file)."""
    saved, savefig = [], matplotlib.figure.Figure.savefig

    def keep(fig, *args, **kwargs):
        saved.append(fig)
        return savefig(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    return saved
