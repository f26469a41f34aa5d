# kubectl apply -k docker/k8s   (after `kubectl create secret generic chaser-token
# --from-literal=token=...`, optional: without it the services run without a token).
# Images from your registry: `kustomize edit set image chaser-sim=REGISTRY/chaser-sim:TAG`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - detector.yaml
  - sim.yaml
  - trainer.yaml
