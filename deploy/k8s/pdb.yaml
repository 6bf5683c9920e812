apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: wmunit
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: wmunit
