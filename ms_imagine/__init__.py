from ms_imagine import tasks  # noqa: F401  (registers every env id)
