"""One compute thread per worker process: imported first by a pool's forkserver, before numpy or torch.

A pool runs one worker per core, each one episode at a time; OpenMP, OpenBLAS and MKL (and torch's intra-op
pool, which reads ``OMP_NUM_THREADS``) would otherwise start a thread per core in every worker, so two workers on
two cores run four busy threads that preempt each other. A value already in the environment is kept (a user who
sets it knows better); the driver's own libraries, loaded before, are untouched. Thread counts change no row:
these libraries split work across threads by output block, and the learned models already run on one thread.

The forkserver itself stays one thread, since it forks every worker: pyarrow's bundled jemalloc (pandas imports
pyarrow) starts a background thread when its library loads, unless ``JE_ARROW_MALLOC_CONF`` turns it off. That
allocator is not even pyarrow's default pool (mimalloc is), so nothing is lost; a value already set is kept.
"""

import os

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

for _name in THREAD_VARIABLES:
    os.environ.setdefault(_name, "1")
os.environ.setdefault("JE_ARROW_MALLOC_CONF", "background_thread:false")
