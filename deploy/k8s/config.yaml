# Settings shared by the API and worker Deployments: each key is the environment variable
# of an `ursa serve` / `ursa worker` flag (`ursa serve --help` lists them).
apiVersion: v1
kind: ConfigMap
metadata:
  name: ursa-config
  labels:
    app.kubernetes.io/name: ursa
data:
  # Picture bytes: one bucket shared by every replica (credentials in the Secret).
  URSA_BLOB_URL: "s3://ursa-pictures/prod"
  AWS_REGION: "eu-central-1"
  # An S3-compatible service inside the cluster (MinIO, Ceph); leave out for AWS S3.
  AWS_ENDPOINT_URL: "http://minio.storage.svc:9000"
  AWS_ALLOW_HTTP: "true"
  URSA_JOB_LEASE_SECS: "30"
  URSA_JOB_MAX_ATTEMPTS: "3"
  URSA_MAX_CONCURRENT_JOBS: "2"
  URSA_REQUEST_DEADLINE: "30s"
  URSA_LOG_FORMAT: "json"
---
# The database URL and the S3 credentials. An example: create the real one with
#   kubectl create secret generic ursa-secrets \
#     --from-literal=URSA_DATABASE_URL=postgres://ursa:...@postgres.db.svc/ursa \
#     --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=...
# API tokens live in the database: make the first with
#   kubectl exec deploy/ursa-api -- ursa tokens create --scope admin --name ops
apiVersion: v1
kind: Secret
metadata:
  name: ursa-secrets
  labels:
    app.kubernetes.io/name: ursa
type: Opaque
stringData:
  URSA_DATABASE_URL: "postgres://ursa:change-me@postgres.db.svc:5432/ursa"
  AWS_ACCESS_KEY_ID: "change-me"
  AWS_SECRET_ACCESS_KEY: "change-me"
