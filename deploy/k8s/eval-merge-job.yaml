# Combines the shard reports of eval-job.yaml into the report one unsharded run would write.
# A missing or duplicated shard is an error and writes nothing.
apiVersion: batch/v1
kind: Job
metadata:
  name: wmunit-eval-merge
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: merge
          image: wmunit
          args: ["eval", "merge", "/reports/shard-0.json", "/reports/shard-1.json", "/reports/shard-2.json", "/reports/shard-3.json", "--out", "/reports/report.json", "--csv", "/reports/per-video.csv"]
          volumeMounts:
            - name: reports
              mountPath: /reports
      volumes:
        - name: reports
          persistentVolumeClaim:
            claimName: wmunit-eval-reports
