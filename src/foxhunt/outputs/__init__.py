"""Output files, each written atomically (`files`: CSV, JSON, Parquet; `export`: GeoJSON, KML,
QGroundControl missions), and the figures (`plots`, the one module that imports matplotlib)."""

__all__ = ["export", "files", "plots"]
