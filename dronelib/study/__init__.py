"""The study itself: what a notebook records, the claim rules, the profile sizes, sweeps, the
experiments behind each notebook, and the papermill pipeline with its README report.

``python -m dronelib.study run --profile full|smoke`` and ``python -m dronelib.study report``.
"""
