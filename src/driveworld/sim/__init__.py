"""The embedded, procedurally generated 4D driving world (town, traffic, expert ego, sensors, labels)."""
