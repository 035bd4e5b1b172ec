# What robots reach: gRPC (TLS + token) and Zenoh (TLS). Metrics are not on this Service, and
# AdminService is off on the pods' non-loopback listener (deploy/SECURITY.md). A ClusterIP
# balances connections, not calls: a robot's channel stays on one pod until the pod closes it
# (--max-connection-age-s in deployment.yaml), then reconnects to any pod. No stickiness is
# needed: the episode's state travels with its steps (SCALING.md).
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
# Headless twin: resolves to every ready pod, for client-side round robin over all of them
# (channel target dns:///insight-sidecar-replicas.<namespace>.svc.cluster.local:50051 with the
# round_robin policy; every call goes to the next pod) and for a gRPC-aware proxy's endpoints.
# gRPC resolves the name again when a connection closes, so the max connection age also brings
# new pods into the rotation (SCALING.md).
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
