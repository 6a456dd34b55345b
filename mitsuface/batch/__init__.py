"""Fitting datasets: many fits, resumable, on a local pool of warm workers or on Dask.

The entry point is :func:`mitsuface.batch.coordinator.fit_batch` (``mitsuface fit-batch`` on the
command line).  Each job runs :func:`mitsuface.results.run.fit_and_write`, as ``mitsuface fit``
does.  The modules here are its parts:

* :mod:`.coordinator` -- :func:`~.coordinator.fit_batch`: hands out the jobs, retries, resumes, writes the results;
* :mod:`.jobs` -- one job (the photos of one person), its key and the "complete and valid" test;
* :mod:`.manifest` -- jobs from a CSV manifest or a folder of images;
* :mod:`.worker` -- what runs in a worker process: set-up once (model, variant, warm-up),
  identity, one job;
* :mod:`.executors` -- where jobs run: a local pool of warm processes, or a Dask cluster;
* :mod:`.report` -- ``results.csv``, ``results.json``, ``report.html`` and thumbnails;
* :mod:`.progress` -- the live progress line.

Importing this package imports neither Mitsuba nor Dask.
"""
