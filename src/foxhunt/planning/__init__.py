"""Planning: design criteria, UAV motion and constraints, and the planners."""
