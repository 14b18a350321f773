"""Shared test settings: hypothesis is seeded and bounded so CI runs are repeatable."""

from hypothesis import HealthCheck, settings

settings.register_profile(
    "sunram",
    derandomize=True,
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("sunram")
