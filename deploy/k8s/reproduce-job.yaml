# Table I as 4 shards (an Indexed Job: Kubernetes sets JOB_COMPLETION_INDEX in each pod;
# JOB_COMPLETION_COUNT must equal `completions`). Each pod runs `mact reproduce` on its share of
# the plan's units (each setting's networks: unit i goes to shard i % 4) with local servers on
# its own cores, over one working folder and one archive on a shared volume (ReadWriteMany);
# the datasets are collected once under a lock. reproduce-table.yaml then writes the table from
# every report. A pod that is restarted resumes its unfinished stages.
apiVersion: batch/v1
kind: Job
metadata:
  name: mact-reproduce
  labels:
    app.kubernetes.io/name: mact-reproduce
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 3
  maxFailedIndexes: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mact-reproduce
    spec:
      restartPolicy: Never
      containers:
        - name: reproduce
          image: ghcr.io/tissuescan/tissuescan:latest
          args:
            - mact
            - reproduce
            - --preset
            - cpu
            - --out
            - /work/out/reproduce-cpu
            - --archive
            - /work/results/cpu
            - --results
            - /work/RESULTS.md
            - --local-servers
            - "2"
          env:
            - name: JOB_COMPLETION_COUNT
              value: "4"
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: work
              mountPath: /work
      volumes:
        - name: work
          persistentVolumeClaim:
            claimName: mact-reproduce
