"""Flight data: recorded TOA logs and `foxhunt locate` (`flightlog`), and the real-time step of
`foxhunt plan` (`realtime`: parse a message, step the filter and planner, serialize the answer)."""

__all__ = ["flightlog", "realtime"]
