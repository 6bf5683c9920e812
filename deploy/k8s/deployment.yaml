apiVersion: apps/v1
kind: Deployment
metadata:
  name: wmunit
  labels:
    app.kubernetes.io/name: wmunit
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: wmunit
  template:
    metadata:
      labels:
        app.kubernetes.io/name: wmunit
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # Above the server's drain time (--shutdown-grace-s) plus the probes' last period, so a
      # rolling update lets in-flight rollouts finish before the kubelet sends SIGKILL.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: wmunit
          image: wmunit
          # The argument line is checked against the binary in CI (tests/deploy_commands.rs).
          args: ["serve", "--checkpoint", "/usr/local/share/wmunit/weights/wm-unit-tabletop", "--addr", "0.0.0.0:50051", "--metrics-addr", "0.0.0.0:9090", "--max-batch", "8", "--max-queue", "32", "--shutdown-grace-s", "30", "--log-format", "json"]
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9090
          env:
            - name: WMUNIT_LOG
              value: info
          # Native gRPC probes on grpc.health.v1 (Kubernetes >= 1.27): the server reports
          # NOT_SERVING for the world-model service as soon as it starts draining.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: wmunit.v1.WorldModel
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            failureThreshold: 3
          # Measured (deploy/README.md, "Resources"): 149 MiB peak for the shipped unit checkpoint
          # serving batches of 8; the request leaves 3x headroom, the limit 7x.
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
