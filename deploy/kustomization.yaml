# The whole deployment: vln-server replicas, Envoy hashing `x-episode-id`, Redis as the
# session store.   kubectl apply -k deploy
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: vln
resources:
  - k8s
  - envoy
components:
  - redis
