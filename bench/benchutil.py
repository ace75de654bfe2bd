"""The benchmarks' helpers live in the package (``casa_plugin.experiments.benchmarks``); this name stays
for the scripts that still import it from here."""

from casa_plugin.experiments.benchmarks import machine, room_data, rss_mb, timed_step  # noqa: F401
