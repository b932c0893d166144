# A single Redis for the session store: sessions are short-lived (idle TTL) and rebuildable,
# so no persistence; if Redis is lost the servers degrade to in-memory sessions (warning +
# vln_session_store_errors_total) and only failover is lost until it is back. For HA, point
# VLN_SESSION_STORE at a managed Redis or a Sentinel-fronted primary instead.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vln-redis
  labels:
    app.kubernetes.io/name: vln-redis
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: vln-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vln-redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7.4-alpine
          args:
            - --save
            - ""
            - --appendonly
            - "no"
            - --maxmemory
            - 1gb
            - --maxmemory-policy
            - volatile-ttl
          ports:
            - name: redis
              containerPort: 6379
          resources:
            requests:
              cpu: 250m
              memory: 1100Mi
            limits:
              memory: 1500Mi
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: 6379
            periodSeconds: 10
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
---
apiVersion: v1
kind: Service
metadata:
  name: vln-redis
  labels:
    app.kubernetes.io/name: vln-redis
spec:
  selector:
    app.kubernetes.io/name: vln-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
