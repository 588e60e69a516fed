"""The robot cell's server: ``fgam serve`` (needs the ``serve`` extra: FastAPI, uvicorn).

Modules, one job each:

* :mod:`fgam.serve.service` - the shared state and the request path (admission, decode,
  localize, robot mm, keep, log), used by both front ends;
* :mod:`fgam.serve.app` and :mod:`fgam.serve.routes` - the FastAPI app and its routers;
* :mod:`fgam.serve.tcp` - the TCP line protocol for robot controllers;
* :mod:`fgam.serve.log` - the SQLite results log;
* :mod:`fgam.serve.store` - kept images under a disk cap;
* :mod:`fgam.serve.decode` - image bodies checked and decoded;
* :mod:`fgam.serve.affinity` - the hasher thread kept off the localizing worker's core;
* :mod:`fgam.serve.memory` - the C allocator's thresholds, so that request buffers are
  reused;
* :mod:`fgam.serve.stats` - production statistics (``fgam stats``);
* ``static/`` - the operators' page.

Importing this package imports neither FastAPI nor uvicorn: ``fgam stats`` works without
the extra. Only :mod:`fgam.serve.app`, :mod:`fgam.serve.routes` and
:mod:`fgam.serve.models` need it.
"""
