"""Mesh evaluation: the ScanNet / Replica protocols, culling to what the training cameras saw,
region-aware breakdowns and error maps (``casa eval``, ``casa regions``)."""
