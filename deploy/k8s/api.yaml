# API replicas: HTTP and gRPC, no background jobs (`--no-workers`; the worker Deployment runs
# them). Any number of replicas over one PostgreSQL database and one bucket.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ursa-api
  labels:
    app.kubernetes.io/name: ursa
    app.kubernetes.io/component: api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: ursa
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ursa
        app.kubernetes.io/component: api
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # In-flight requests finish and watch streams end on SIGTERM, within the request
      # deadline (30 s).
      terminationGracePeriodSeconds: 45
      containers:
        - name: ursa
          image: ursa:0.1.0
          args: ["serve", "--no-workers", "--http-addr", "0.0.0.0:8080", "--grpc-addr", "0.0.0.0:50051"]
          envFrom:
            - configMapRef:
                name: ursa-config
            - secretRef:
                name: ursa-secrets
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 50051
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
          livenessProbe:
            # The gRPC health service (grpc.health.v1), which ursa serves.
            grpc:
              port: 50051
            periodSeconds: 10
            failureThreshold: 6
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          env:
            # Synchronous clusterings use every core the limit gives.
            - name: RAYON_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
            - name: URSA_MAX_REQUEST_MEMORY
              value: 1GiB
          volumeMounts:
            - name: scratch
              mountPath: /var/lib/ursa
      volumes:
        - name: scratch
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: ursa
  labels:
    app.kubernetes.io/name: ursa
spec:
  selector:
    app.kubernetes.io/name: ursa
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
