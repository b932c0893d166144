# vln-server replicas. Sizing (deploy/README.md): one replica = 2 cores; on the reference
# machine it answered 117 steps/s at 1 episode and 196-271 steps/s at 16-64 concurrent
# episodes (server/README.md, server/bench/loopback.sh). Sessions cost up to ~0.55 MB each
# with the default model (80 tokens, hidden 192, 4 layers), so 2048 sessions fit in ~1.1 GiB.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vln-server
  labels:
    app.kubernetes.io/name: vln-server
spec:
  replicas: 3
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: vln-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vln-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # Drain: preStop waits for the endpoint removal to reach Envoy, then SIGTERM turns health
      # NOT_SERVING, refuses new episodes and lets in-flight steps finish (VLN_SHUTDOWN_GRACE);
      # the grace period covers all of it with room to spare.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: vln-server
      containers:
        - name: vln-server
          image: vln-server
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          env:
            - name: VLN_LISTEN
              value: "0.0.0.0:50051"
            - name: VLN_METRICS_LISTEN
              value: "0.0.0.0:9464"
            - name: VLN_LOG_FORMAT
              value: json
            - name: VLN_MAX_SESSIONS
              value: "2048"
            - name: VLN_SHUTDOWN_GRACE
              value: "25"
            # Same secret on every replica, so a resume token from one works on all.
            - name: VLN_RESUME_SECRET
              valueFrom:
                secretKeyRef:
                  name: vln-resume-secret
                  key: secret
                  optional: true
          resources:
            requests:
              cpu: "2"
              memory: 1536Mi
            limits:
              memory: 2Gi
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            grpc:
              port: 50051
              service: vln.v1.Navigator
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
