# approxik: one image for the router, the coordinator and the workers.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /opt/approxik
COPY pyproject.toml README.md ./
COPY approxik ./approxik
COPY protocol ./protocol
COPY coordinator ./coordinator
COPY worker ./worker
RUN pip install --no-cache-dir . \
    # compile the numba kernels once at build time so containers start fast
    && python -c "import approxik; [approxik.make_problem('viapoint', s).evaluate([0.0] * (350 if s == 'joint' else 300)) for s in approxik.SPACES]"

WORKDIR /work
CMD ["approxik", "--help"]
