"""Benchmark toolkit: dataset readers, OPE metrics, tracker adapters, runner, report, plots, bench.

- ``readers``: test-set layouts → :class:`~tracker.eval.sequences.Sequence` (lazy RGB frames + GT).
- ``metrics``: success AUC (IoU > 0:0.05:1), precision at 20 px, normalised precision
  (0:0.01:0.5); absent-target frames excluded; a dataset's score is the mean of its sequences'
  curves (the UAV123 / OTB / pysot convention, which reproduces the peer cross-check).
- ``trackers``: ``tsiamtpn``, ``siamtpn``, ``vittrack``, ``nanotrack``, ``mil``, ``kcf``, ``csrt``
  behind ``initialize(frame_rgb, box)`` / ``track(frame_rgb) -> TrackResult``.
- ``runner``: one-pass runs and raw results; ``report`` / ``plots``: tables, JSON, PNG curves;
  ``bench``: latency at 1280×720; ``cli``: ``tsiamtpn eval`` and ``tsiamtpn bench``.
"""
