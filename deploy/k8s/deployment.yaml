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
      # Replicas spread across nodes (hard: a node's loss takes at most its share) and across
      # zones where the nodes carry topology.kubernetes.io/zone (soft: a one-zone cluster still
      # schedules every replica).
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: DoNotSchedule
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: insight-sidecar
          matchLabelKeys: ["pod-template-hash"]
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: insight-sidecar
          matchLabelKeys: ["pod-template-hash"]
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        # Secret files are group-readable by this group only (defaultMode 0440 below).
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sidecar
          image: insight-sidecar:0.1.0
          imagePullPolicy: IfNotPresent
          # Flags of the image's entry point (`insight serve`) that every replica must share; the
          # rest comes from the ConfigMap. The state key signs each episode's state, which each
          # reply carries and the episode's next step brings back: with one key for all replicas
          # any replica scores any step, so no call needs to stick to a pod (SCALING.md). While
          # the key is rotated, add "--state-previous-key-file", "/etc/insight/state/previous.key".
          # A connection is closed (GOAWAY) after 30 s, calls in flight finishing, so robots
          # reconnect and re-resolve and a pod the autoscaler adds gets its share.
          args: ["--state-key-file", "/etc/insight/state/state.key", "--max-connection-age-s", "30"]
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
          # Three probes, three questions. startupProbe: has the first start finished (torch and
          # the model; the image carries the compiled runtime for its build machine's CPU, a node
          # with other CPU flags compiles or serves eager: up to minutes)? Until it
          # succeeds the other two do not run. readinessProbe: should robots be sent here? gRPC
          # health SERVING; NOT_SERVING while draining on SIGTERM, so the pod leaves the Service.
          # livenessProbe: does the process answer at all? GET /livez on the metrics listener,
          # which stays ok while draining: a draining pod is not dead and is not restarted.
          startupProbe:
            exec:
              # kubelet's native gRPC probe cannot speak TLS: grpc.health.v1 over mutual TLS
              # with the pod's own certificate (issued for server and client auth), SERVING once
              # the model is loaded and compiled.
              command: ["python", "-m", "insight_server.probe", "--ca", "/etc/insight/tls/ca.crt",
                        "--cert", "/etc/insight/tls/tls.crt", "--key", "/etc/insight/tls/tls.key",
                        "--server-name", "insight-sidecar"]
            periodSeconds: 5
            timeoutSeconds: 3
            # 5 s x 180 = 15 minutes for the first model compile before the pod is restarted
            failureThreshold: 180
          readinessProbe:
            exec:
              # as startupProbe: SERVING once the model is loaded, NOT_SERVING while draining
              command: ["python", "-m", "insight_server.probe", "--ca", "/etc/insight/tls/ca.crt",
                        "--cert", "/etc/insight/tls/tls.crt", "--key", "/etc/insight/tls/tls.key",
                        "--server-name", "insight-sidecar"]
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /livez
              port: metrics
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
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
            - name: tls
              mountPath: /etc/insight/tls
              readOnly: true
            - name: tokens
              mountPath: /etc/insight/tokens
              readOnly: true
            - name: state-key
              mountPath: /etc/insight/state
              readOnly: true
      volumes:
        - name: tmp
          emptyDir: {}
        # kubernetes.io/tls Secret with ca.crt (cert-manager writes all three keys).
        - name: tls
          secret:
            secretName: insight-sidecar-tls
            defaultMode: 0440
        # Opaque Secret with the key auth-token (the scoring token robots present).
        - name: tokens
          secret:
            secretName: insight-sidecar-tokens
            defaultMode: 0440
        # Opaque Secret with the key state.key: at least 32 random bytes, one for the whole fleet
        # (kubectl create secret generic insight-sidecar-state-key
        # --from-file=state.key=<(head -c 32 /dev/urandom)), and previous.key while rotating.
        - name: state-key
          secret:
            secretName: insight-sidecar-state-key
            defaultMode: 0440
