# approxik: one image for the router, the coordinator and the workers.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/opt/numba-cache

WORKDIR /opt/approxik
# the exact versions of the lock file first (a layer that stays cached while only the code changes)
COPY requirements/lock.txt ./requirements/lock.txt
# the Rerun viewer (300 MB) is left out: containers write recordings, they never show them
RUN pip install --no-cache-dir --require-hashes -r requirements/lock.txt \
    && rm -f "$(python -c 'import os, rerun_cli; print(os.path.dirname(rerun_cli.__file__))')/rerun"
COPY pyproject.toml README.md ./
COPY approxik ./approxik
COPY protocol ./protocol
COPY coordinator ./coordinator
COPY worker ./worker
COPY docker/run-as-owner docker/own-numba-cache /usr/local/bin/
# install from the wheel, then check (and compile the numba kernels once, so containers start fast) from outside the
# source tree, which is removed: the image runs what the wheel installed
RUN pip install --no-cache-dir --no-deps . \
    && cd / && rm -rf /opt/approxik \
    && python -c "import approxik, approxik.problems, coordinator.cli, worker.main; [approxik.make_problem('viapoint', s).evaluate([0.0] * (350 if s == 'joint' else 300)) for s in approxik.SPACES]" \
    && approxik --help > /dev/null && approxik-worker --help > /dev/null \
    # the compiled kernels: root's, read-only; each user of a container works on its own copy (own-numba-cache)
    && chmod -R u=rwX,go=rX /opt/numba-cache

WORKDIR /work
ENTRYPOINT ["own-numba-cache"]
CMD ["approxik", "--help"]
