"""Machinery shared by the tools and the tests: start a Stride server (``server``), create and
drop temporary PostgreSQL databases (``postgres``), sample processes from /proc (``procs``), a
light keep-alive HTTP client (``http``), and the reliability runs' drivers (``backends``,
``api``, ``fault_replay``, ``crash``, ``fuzz``). Nothing here imports the service's code; the
service runs as a subprocess."""
