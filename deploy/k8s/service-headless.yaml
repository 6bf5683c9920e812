# DNS returns every ready pod's address: `wmunit rollout --server dns:///wmunit-headless:50051`
# (and the Rust client) resolve it and spread requests across the pods.
apiVersion: v1
kind: Service
metadata:
  name: wmunit-headless
  labels:
    app.kubernetes.io/name: wmunit
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: wmunit
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
