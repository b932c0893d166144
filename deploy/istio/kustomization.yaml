# In an Istio mesh: the server plus the DestinationRule/VirtualService (no Envoy Deployment).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: vln
resources:
  - ../k8s
  - destinationrule.yaml
components:
  - ../redis
patches:
  - target:
      kind: Namespace
      name: vln
    patch: |-
      - op: add
        path: /metadata/labels/istio-injection
        value: enabled
