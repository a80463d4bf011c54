"""The overview: read-only figures for dashboards, computed from SQL (so any API process answers the same)."""
