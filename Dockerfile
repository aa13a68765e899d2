# The Stride decision service: migrations, then uvicorn on 0.0.0.0:8000 (as a non-root user).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    STRIDE_DATABASE_URL=sqlite:////app/data/stride.db \
    STRIDE_DATA_DIR=/app/data

WORKDIR /app
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin stride

# Dependencies first (cached while only the code changes), then the code.
COPY pyproject.toml README.md ./
RUN mkdir -p app sim && touch app/__init__.py sim/__init__.py && pip install . && pip uninstall -y stride
COPY alembic.ini ./
COPY migrations ./migrations
COPY app ./app
RUN pip install --no-deps -e . && mkdir -p /app/data && chown stride:stride /app/data

USER stride
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
CMD ["sh", "-c", "alembic upgrade head && exec uvicorn app.main:app --host 0.0.0.0 --port ${STRIDE_PORT:-8000}"]
