apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: insight-sidecar
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: insight-sidecar
