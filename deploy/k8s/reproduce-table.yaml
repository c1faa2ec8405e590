# After mact-reproduce succeeded: the table from every shard's reports (`--table-only` runs
# nothing), into /work/RESULTS.md; copy /work/results/cpu into docs/results/cpu to commit it.
apiVersion: batch/v1
kind: Job
metadata:
  name: mact-reproduce-table
  labels:
    app.kubernetes.io/name: mact-reproduce-table
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: table
          image: ghcr.io/tissuescan/tissuescan:latest
          args:
            - mact
            - reproduce
            - --preset
            - cpu
            - --table-only
            - --out
            - /work/out/reproduce-cpu
            - --archive
            - /work/results/cpu
            - --results
            - /work/RESULTS.md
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
