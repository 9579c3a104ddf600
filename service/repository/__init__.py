"""Every query and write of the service, one module per resource as in ``api/routes/``
(routes, workers and the command line call these; no SQL elsewhere):

- :mod:`.projects`, :mod:`.cameras`, :mod:`.images`, :mod:`.points` (points, their image
  measurements and the gcp_list.txt import), :mod:`.jobs`, :mod:`.results`, :mod:`.service`
  (the queue's depth and the workers seen, for /v1/info), :mod:`.keys` (API keys);
- :mod:`.common`: paging by cursor, a row by id, the commits that turn a race into a conflict
  (or a 404), the database's upsert (``INSERT ... ON CONFLICT DO UPDATE``).

Each function takes a :class:`~sqlalchemy.orm.Session`, checks what it is given, and raises the
errors of :mod:`service.errors` naming the field, line or point; a function that writes commits
once at its end, so a rejected request changes nothing. Callers import the module they need
(``from service.repository import cameras as repo``); this package re-exports nothing.
"""
