"""Shape priors: training (``dist-train``), SDF samples and their sign checks, evaluation,
loading by name, and the shape sources they learn from (procedural categories, mesh folders)."""
