# Scales on CPU: a busy replica's scheduler keeps its cores near full. Scaling on queue depth
# instead (wmunit_queue_depth from /metrics) needs the Prometheus adapter; see deploy/README.md.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: wmunit
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: wmunit
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
