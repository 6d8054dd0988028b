"""Defect detection: cracks (segmentation + measurement); water inlets come later."""
