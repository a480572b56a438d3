"""Figures, animation, summary.json and report.html of a run folder, and the ``reproduce``
pipeline (the top layer: it imports every layer below)."""
