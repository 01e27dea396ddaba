"""API routes grouped by resource; app.main includes the routers listed in ROUTE_MODULES."""
