"""The studio's view of a dataset: :mod:`viewers.dataset_view` (shared with ``beverse record``, which cannot import
``app``)."""
from __future__ import annotations

from viewers.dataset_view import (CHECKED_INPUTS, DatasetView, SampleSource, UnknownToken, UnusableSample,
                                  check_item)

__all__ = ["CHECKED_INPUTS", "DatasetView", "SampleSource", "UnknownToken", "UnusableSample", "check_item"]
