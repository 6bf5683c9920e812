# Data-parallel training of the world model as an Indexed Job: pod i is rank i of 2 (one pod per
# node; each uses its node's cores), rank 0 listens on port 29500 and the others find it through
# the headless Service (pod hostnames wmunit-train-<index>.wmunit-train). --batch is the global
# batch, split across the ranks. Checkpoints go to the `wmunit-train-ckpt` claim (ReadWriteMany:
# every rank reads it on --resume; only rank 0 writes); data and weights come from claims too.
#   kubectl apply -f deploy/k8s/train-job.yaml
#   kubectl logs -f job/wmunit-train          # rank 0 logs the steps and the evaluations
# To resume after a failure, delete the Job and apply it again (--resume picks up the claim's
# last checkpoint). Change the rank count in one place: completions, parallelism, --world-size.
# The argument line is parsed by tests/deploy_commands.rs.
apiVersion: v1
kind: Service
metadata:
  name: wmunit-train
spec:
  clusterIP: None
  # The ranks must find rank 0 before any pod is ready (a training pod has no readiness probe).
  publishNotReadyAddresses: true
  selector:
    job-name: wmunit-train
  ports:
    - name: rendezvous
      port: 29500
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: wmunit-train-ckpt
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 2Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: wmunit-train
spec:
  completionMode: Indexed
  completions: 2
  parallelism: 2
  # A lost rank stops the others (their next all-reduce fails): restart the whole Job.
  backoffLimit: 0
  template:
    spec:
      subdomain: wmunit-train
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: train
          image: wmunit
          env:
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          args: ["train", "wm", "--data", "/data/human", "--data", "/data/humanoid", "--autoencoder", "/weights/autoencoder-tabletop", "--cond", "unit", "--tokenizer", "/weights/wm-unit-tabletop/tokenizer", "--horizon", "16", "--steps", "8000", "--batch", "16", "--lr", "5e-4", "--ema", "0.995", "--moving-weight", "1", "--context-noise", "0.2", "--latent-cache", "/cache", "--out", "/ckpt/wm", "--resume", "--world-size", "2", "--rank", "$(JOB_COMPLETION_INDEX)", "--master", "wmunit-train-0.wmunit-train:29500"]
          ports:
            - containerPort: 29500
              name: rendezvous
          resources:
            requests:
              cpu: "8"
              memory: 8Gi
            limits:
              memory: 16Gi
          volumeMounts:
            - name: data
              mountPath: /data
              readOnly: true
            - name: weights
              mountPath: /weights
              readOnly: true
            - name: ckpt
              mountPath: /ckpt
            - name: cache
              mountPath: /cache
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: wmunit-train-data
            readOnly: true
        - name: weights
          persistentVolumeClaim:
            claimName: wmunit-weights
            readOnly: true
        - name: ckpt
          persistentVolumeClaim:
            claimName: wmunit-train-ckpt
        # Each rank's own latent cache (ranks never share one).
        - name: cache
          emptyDir: {}
