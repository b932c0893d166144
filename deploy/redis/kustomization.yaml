# Component: adds Redis and points every vln-server replica at it (VLN_SESSION_STORE), so an
# episode survives the loss of its replica.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - redis.yaml
patches:
  - target:
      kind: Deployment
      name: vln-server
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: VLN_SESSION_STORE
          value: redis://vln-redis:6379
