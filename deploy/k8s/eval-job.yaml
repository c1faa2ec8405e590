# One evaluation job in 4 shards (an Indexed Job: Kubernetes sets JOB_COMPLETION_INDEX in each
# pod; JOB_COMPLETION_COUNT must equal `completions`). Each shard writes
# /results/$JOB/shard-I-of-4/report.{json,csv,md}; eval-merge.yaml then writes the whole report.
# Needs two volumes: the trained run (read-only) and a shared results volume (ReadWriteMany).
apiVersion: batch/v1
kind: Job
metadata:
  name: mact-eval
  labels:
    app.kubernetes.io/name: mact-eval
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 2
  maxFailedIndexes: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mact-eval
    spec:
      restartPolicy: Never
      containers:
        - name: eval
          image: ghcr.io/tissuescan/tissuescan:latest
          args:
            - mact
            - eval
            - --policy
            - /models/mact_t15_k5
            - --task
            - raster
            - --episodes
            - "200"
            - --seed
            - "1000"
            - --servers
            - tissue-scan:50051
            - --sessions-per-server
            - "1"
            - --out
            - /results/mact_t15_k5-raster
          env:
            - name: JOB_COMPLETION_COUNT
              value: "4"
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: results
              mountPath: /results
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: mact-models
            readOnly: true
        - name: results
          persistentVolumeClaim:
            claimName: mact-results
