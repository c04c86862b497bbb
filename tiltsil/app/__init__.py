"""The application floor: the ``tiltsil`` command and ``tiltsil reproduce``.

It is the only layer allowed to import every package (docs/ARCHITECTURE.md).
"""
