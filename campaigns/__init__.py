"""Campaigns: many flights or envelope solves over axes of a mission/vehicle, on Dask.

``spec`` (campaign files -> cases), ``cases`` (one case on a worker), ``engine`` (Dask,
incremental Parquet, resume), ``report`` (summary.md, plots), ``cli`` (``tiltsil campaign``).
Sits beside :mod:`tiltsil.missions` (imports missions, allocator, ...; nothing below imports it).
"""
