"""Flight data: recorded TOA logs and `foxhunt locate` (`flightlog`; the workflow in `locating`), the real-time step of
`foxhunt plan` (`plan_engine`: parse a message, step the filter and planner, serialize the answer),
`foxhunt ingest` (`ingest`: autopilot logs and the payload's TOA file -> flightlog's format,
on exact GPS time from `gpstime`), and `foxhunt fly` (`fly`: the live loop over MAVLink links
from `mavlink`)."""

__all__ = ["flightlog", "fly", "gpstime", "ingest", "locating", "mavlink", "plan_engine"]
