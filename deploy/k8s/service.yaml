# What robots reach: gRPC (TLS + token) and Zenoh (TLS). Metrics are not on this Service, and
# AdminService is off on the pods' non-loopback listener (deploy/SECURITY.md).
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
    - name: zenoh
      port: 7447
      targetPort: zenoh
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
---
# For Prometheus only (the ServiceMonitor selects it); networkpolicy.yaml admits the monitoring
# namespace alone to this port.
apiVersion: v1
kind: Service
metadata:
  name: insight-sidecar-metrics
  labels:
    app.kubernetes.io/name: insight-sidecar
    app.kubernetes.io/component: metrics
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: insight-sidecar
  ports:
    - name: metrics
      port: 9464
      targetPort: metrics
