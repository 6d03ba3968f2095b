"""Flight data: recorded TOA logs and `foxhunt locate` (`flightlog`), the real-time step of
`foxhunt plan` (`realtime`: parse a message, step the filter and planner, serialize the answer),
and `foxhunt ingest` (`ingest`: autopilot logs and the payload's TOA file -> flightlog's format,
on exact GPS time from `gpstime`)."""

__all__ = ["flightlog", "gpstime", "ingest", "realtime"]
