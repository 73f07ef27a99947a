"""Baking stages: repair → exact signed distance → quantize & tile (one module per stage)."""
