# Who may reach the sidecar pods: robots' pods (label insight.example/robot: "true", any
# namespace) on gRPC and Zenoh; the monitoring namespace on metrics; nothing else. Egress: DNS
# and the Zenoh routers only. Requires a CNI that enforces NetworkPolicy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: insight-sidecar
  labels:
    app.kubernetes.io/name: insight-sidecar
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: insight-sidecar
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - from:
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              insight.example/robot: "true"
      ports:
        - port: 50051
          protocol: TCP
        - port: 7447
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9464
          protocol: TCP
  egress:
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              k8s-app: kube-dns
      ports:
        - port: 53
          protocol: UDP
        - port: 53
          protocol: TCP
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: zenoh-router
      ports:
        - port: 7447
          protocol: TCP
