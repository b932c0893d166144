# The Istio equivalent of deploy/envoy/envoy.yaml: the sidecars hash `x-episode-id` onto a
# ring of vln-server replicas, so every unary call of an episode reaches the same replica.
# Apply instead of deploy/envoy in a mesh:  kubectl apply -k deploy/istio
apiVersion: networking.istio.io/v1
kind: DestinationRule
metadata:
  name: vln-server
spec:
  host: vln-server.vln.svc.cluster.local
  trafficPolicy:
    loadBalancer:
      consistentHash:
        httpHeaderName: x-episode-id
        ringHash:
          minimumRingSize: 1024
    outlierDetection:
      consecutiveGatewayErrors: 3
      interval: 5s
      baseEjectionTime: 30s
      maxEjectionPercent: 50
---
# Retries only where the request never ran (a Step is not idempotent).
apiVersion: networking.istio.io/v1
kind: VirtualService
metadata:
  name: vln-server
spec:
  hosts:
    - vln-server.vln.svc.cluster.local
  http:
    - match:
        - uri:
            prefix: /vln.v1.Navigator/
      route:
        - destination:
            host: vln-server.vln.svc.cluster.local
            port:
              number: 50051
      timeout: 0s
      retries:
        attempts: 2
        retryOn: connect-failure,refused-stream,unavailable
    - route:
        - destination:
            host: vln-server.vln.svc.cluster.local
            port:
              number: 50051
