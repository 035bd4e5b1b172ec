apiVersion: v1
kind: Service
metadata:
  name: insight-sidecar
  labels:
    app.kubernetes.io/name: insight-sidecar
    app.kubernetes.io/component: api
spec:
  selector:
    app.kubernetes.io/name: insight-sidecar
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: zenoh
      port: 7447
      targetPort: zenoh
    - name: metrics
      port: 9464
      targetPort: metrics
---
# Headless twin: lets clients resolve every replica and hash the robot id themselves, so each
# episode stays on one replica (see SCALING.md).
apiVersion: v1
kind: Service
metadata:
  name: insight-sidecar-replicas
  labels:
    app.kubernetes.io/name: insight-sidecar
    app.kubernetes.io/component: replicas
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: insight-sidecar
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
