# A plain ClusterIP Service: fine for many short-lived clients. A long-lived HTTP/2 connection
# stays on the pod it first reached, so clients that hold one channel should use the headless
# Service (service-headless.yaml) and balance on the client side, or go through an L7 proxy.
apiVersion: v1
kind: Service
metadata:
  name: wmunit
  labels:
    app.kubernetes.io/name: wmunit
spec:
  selector:
    app.kubernetes.io/name: wmunit
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
