# The Envoy front proxy (two replicas: the hash is deterministic, so both send an episode
# to the same vln-server replica). Clients connect to the `vln-envoy` Service on port 8080.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vln-envoy
  labels:
    app.kubernetes.io/name: vln-envoy
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: vln-envoy
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vln-envoy
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 101
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.34-latest
          args: ["-c", "/etc/envoy/envoy.yaml", "--log-level", "info"]
          ports:
            - name: grpc
              containerPort: 8080
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
            limits:
              memory: 512Mi
          readinessProbe:
            tcpSocket:
              port: 8080
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: 8080
            periodSeconds: 10
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: config
          configMap:
            name: vln-envoy
---
apiVersion: v1
kind: Service
metadata:
  name: vln-envoy
  labels:
    app.kubernetes.io/name: vln-envoy
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: vln-envoy
  ports:
    - name: grpc
      port: 8080
      targetPort: grpc
      appProtocol: grpc
