# The API on PostgreSQL: `STRIDE_ADMIN_KEY=... docker compose up --build`.
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: stride
      POSTGRES_PASSWORD: stride
      POSTGRES_DB: stride
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U stride -d stride -h 127.0.0.1"]
      interval: 2s
      timeout: 3s
      retries: 30

  api:
    build: .
    environment:
      STRIDE_DATABASE_URL: postgresql+psycopg://stride:stride@db:5432/stride
      STRIDE_ADMIN_KEY: ${STRIDE_ADMIN_KEY:?set STRIDE_ADMIN_KEY to the admin key you want}
    ports:
      - "8000:8000"
    depends_on:
      db:
        condition: service_healthy
    restart: unless-stopped

volumes:
  pgdata: {}
