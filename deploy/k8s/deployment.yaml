apiVersion: apps/v1
kind: Deployment
metadata:
  name: insight-sidecar
  labels:
    app.kubernetes.io/name: insight-sidecar
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: insight-sidecar
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: insight-sidecar
    spec:
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sidecar
          image: insight-sidecar:0.1.0
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef:
                name: insight-sidecar
          ports:
            - name: grpc
              containerPort: 50051
            - name: zenoh
              containerPort: 7447
            - name: metrics
              containerPort: 9464
          # Native gRPC probes query grpc.health.v1: SERVING only once the model is loaded,
          # NOT_SERVING while draining on SIGTERM (so the Service stops routing first).
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 20
            periodSeconds: 10
            failureThreshold: 6
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          resources:
            # Scoring is CPU bound (torch); two cores hold about a hundred robots at 10 Hz.
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
