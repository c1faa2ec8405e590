# TissueScan env servers: one pod per CPU core they get, each a `tissue-scan serve`.
# Probes use Kubernetes' native gRPC health checks against the server's grpc.health.v1 service:
# liveness asks for the server as a whole (""), readiness for the TissueScan service itself.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tissue-scan
  labels:
    app.kubernetes.io/name: tissue-scan
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: tissue-scan
  template:
    metadata:
      labels:
        app.kubernetes.io/name: tissue-scan
    spec:
      containers:
        - name: server
          image: ghcr.io/tissuescan/tissuescan:latest
          # --insecure: plaintext without tokens, acceptable only where the pod network is
          # private to the job (see docs/security.md). For a cluster shared between people, mount
          # a token file and TLS from Secrets instead: --token-file /secrets/tokens
          # --tls-cert /secrets/tls.crt --tls-key /secrets/tls.key (and drop --insecure).
          args: ["tissue-scan", "serve", "--addr", "0.0.0.0:50051", "--insecure", "--log-format", "json"]
          env:
            - name: TISSUE_SCAN_MAX_SESSIONS
              value: "16"
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            initialDelaySeconds: 5
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            grpc:
              port: 50051
              service: tissuescan.v1.TissueScan
            periodSeconds: 5
            timeoutSeconds: 3
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 2Gi
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
---
# Headless: the DNS name resolves to every ready server pod, and `mact eval --servers
# tissue-scan:50051` spreads the episodes over all of them.
apiVersion: v1
kind: Service
metadata:
  name: tissue-scan
  labels:
    app.kubernetes.io/name: tissue-scan
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: tissue-scan
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
