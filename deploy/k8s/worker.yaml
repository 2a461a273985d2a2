# Worker replicas: background jobs only (`ursa worker`), claimed from the shared database
# under leases; one listener for /healthz, /readyz and /metrics. A worker that dies loses
# only its lease (URSA_JOB_LEASE_SECS): another takes its job over.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ursa-worker
  labels:
    app.kubernetes.io/name: ursa
    app.kubernetes.io/component: worker
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: ursa
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ursa
        app.kubernetes.io/component: worker
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # On SIGTERM a worker stops at its job's next checkpoint and hands the job back to the
      # queue; the grace period is longer than a job chunk (seconds) and than the lease
      # (30 s), so a drained pod never leaves a job waiting for its lease to run out.
      terminationGracePeriodSeconds: 90
      containers:
        - name: ursa
          image: ursa:0.1.0
          args: ["worker", "--http-addr", "0.0.0.0:8080"]
          envFrom:
            - configMapRef:
                name: ursa-config
            - secretRef:
                name: ursa-secrets
          ports:
            - name: http
              containerPort: 8080
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
          env:
            # Each job's computation uses the cores of the CPU limit, no more.
            - name: RAYON_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
            - name: URSA_INFERENCE_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
            - name: URSA_JOB_WORKERS
              value: "1"
            # Long jobs (features, view scores, sweeps) split across this many workers: the
            # replica count.
            - name: URSA_JOB_SHARDS
              value: "3"
            - name: URSA_MAX_REQUEST_MEMORY
              value: 6GiB
          volumeMounts:
            - name: scratch
              mountPath: /var/lib/ursa
      volumes:
        - name: scratch
          emptyDir: {}
