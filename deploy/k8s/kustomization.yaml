# kubectl apply -k deploy/k8s   (the serving stack; the evaluation job is applied on its own:
# kubectl apply -f deploy/k8s/eval-job.yaml, see deploy/README.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: wmunit
resources:
  - deployment.yaml
  - service.yaml
  - service-headless.yaml
  - pdb.yaml
  - hpa.yaml
images:
  - name: wmunit
    newName: wmunit
    newTag: latest
