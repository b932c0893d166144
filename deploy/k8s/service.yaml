# Two Services over the same pods:
# - vln-server-headless: one DNS A record per ready pod, for Envoy's STRICT_DNS discovery
#   (Envoy must see every replica to hash episodes onto them);
# - vln-server: a plain ClusterIP for Istio (the DestinationRule hashes on it), for clients
#   that do not need affinity (GetModelInfo, health) and for the Episode stream, which is
#   pinned to one replica by construction.
apiVersion: v1
kind: Service
metadata:
  name: vln-server-headless
  labels:
    app.kubernetes.io/name: vln-server
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: vln-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: v1
kind: Service
metadata:
  name: vln-server
  labels:
    app.kubernetes.io/name: vln-server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: vln-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
