# The vln-server replicas alone, sessions in memory:   kubectl apply -k deploy/k8s
# Everything (plus Envoy with episode affinity and Redis): kubectl apply -k deploy
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: vln
labels:
  - pairs:
      app.kubernetes.io/part-of: vln
resources:
  - namespace.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
images:
  - name: vln-server
    newName: vln-server
    newTag: dev
