apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: vln
resources:
  - deployment.yaml
configMapGenerator:
  - name: vln-envoy
    files:
      - envoy.yaml
