"""Evaluation: pose errors, the scene-level protocol, geometric metrics, readers, benchmarks.

- ``errors``: per-instance translation / symmetric rotation / scale errors and the correctness test.
- ``protocol``: the Vid2CAD scene-level protocol (pool, rank, NMS, cap, greedy match, averages).
- ``geometric``: 3D-IoU, ICP-Rot, ADD-S for geometry without a canonical frame.
- ``scan2cad``: readers for Scan2CAD annotations, benchmark CSVs and per-frame JSON lines.
- ``variants``: the benchmark's named configurations and ablation ladders; ``benchmark``: the
  synthetic benchmark (export predictions, then score them); ``report``: tables
  and plots.
"""
