"""Layer 0: errors, atomic file output, progress, JSON output, packaged resources, geometry.

Nothing here imports any other surgkit package.
"""
