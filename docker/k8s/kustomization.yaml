# The serving image on Kubernetes (docs/SCALING.md):
#   kubectl kustomize docker/k8s                          # render
#   kubectl apply -k docker/k8s                           # apply (the cluster must be able to pull the image)
#   kubectl apply -k docker/k8s/overlays/model-volume     # the same, serving a model from a volume
# The objects live in base/ (an overlay cannot include the folder it sits in). Set the image with
#   cd docker/k8s && kustomize edit set image stereo-rcnn=REGISTRY/stereo-rcnn:TAG
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - base

images:
  - name: stereo-rcnn
    newTag: latest
