# The batch evaluation as an Indexed Job: pod i scores shard i of 4 of the videos on the
# `wmunit-eval-data` claim (pred/ and ref/, paired by relative path) and writes its shard report
# to the `wmunit-eval-reports` claim. When it completes, eval-merge-job.yaml combines the shards:
#   kubectl apply -f deploy/k8s/eval-job.yaml
#   kubectl wait --for=condition=complete --timeout=24h job/wmunit-eval
#   kubectl apply -f deploy/k8s/eval-merge-job.yaml
# The argument lines are run as written by tests/deploy_commands.rs.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: wmunit-eval-reports
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: wmunit-eval
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: eval
          image: wmunit
          env:
            # Set by the Job controller for Indexed Jobs; declared so $(...) expands in args.
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          args: ["eval", "--pred", "/data/pred", "--ref", "/data/ref", "--shard", "$(JOB_COMPLETION_INDEX)/4", "--out", "/reports/shard-$(JOB_COMPLETION_INDEX).json"]
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: data
              mountPath: /data
              readOnly: true
            - name: reports
              mountPath: /reports
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: wmunit-eval-data
            readOnly: true
        - name: reports
          persistentVolumeClaim:
            claimName: wmunit-eval-reports
