"""The HTTP layer: the app factory, dependencies, problem responses, schemas, HTTP input and
routers.

Nothing outside this package imports it except the CLI (which serves the app and speaks its
schemas); the runtime and learning packages below it speak in domain records and errors.
"""
