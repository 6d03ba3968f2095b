"""Output files (CSV, JSON, Parquet, GeoJSON, KML, QGroundControl) and figures."""
