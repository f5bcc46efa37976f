"""Thin HTTP routers: parse, authorise, call the service, shape the response."""
