"""Tasks shipped with recede: one folder each, ``task.xml`` plus ``residual.py``."""
