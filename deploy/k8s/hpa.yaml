apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: insight-sidecar
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: insight-sidecar
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    # A removed pod drains (NOT_SERVING, calls in flight finish) and its robots' next steps go
    # to the other pods with their episodes' state: scaling in loses nothing, but is still slow,
    # so a dip in load does not churn pods (each new pod loads torch and the model).
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
