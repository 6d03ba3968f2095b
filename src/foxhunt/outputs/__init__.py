"""Output files, each written atomically (`files`: CSV, JSON, Parquet; `export`: GeoJSON, KML,
QGroundControl missions), the figures (`plots`, the one module that imports matplotlib) and every
command's output files, one writer each, in one registry (`writers`)."""

__all__ = ["export", "files", "plots", "writers"]
