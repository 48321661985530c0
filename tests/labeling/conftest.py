from .helpers import server, study  # noqa: F401  (fixtures)
