# After mact-eval succeeded: merge its 4 parts into the report of the whole job (refused if a
# part is missing, incomplete or from another job).
apiVersion: batch/v1
kind: Job
metadata:
  name: mact-eval-merge
  labels:
    app.kubernetes.io/name: mact-eval-merge
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: ghcr.io/tissuescan/tissuescan:latest
          command: ["sh", "-c"]
          args:
            - mact eval merge /results/mact_t15_k5-raster/shard-*-of-4 --out /results/mact_t15_k5-raster
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: mact-results
