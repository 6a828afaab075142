# Serve an exported model from a volume instead of the one baked into the image:
#   kubectl apply -k docker/k8s/overlays/model-volume
# Copy MODEL.onnx into the claim stereo-rcnn-models (any ReadOnlyMany-capable storage class) and set
# its file name below; the files must be readable by uid/gid 10001.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base
  - pvc.yaml

configMapGenerator:
  - name: stereo-rcnn-settings
    behavior: merge
    literals:
      - STEREO_RCNN_MODEL=/models/model.onnx

patches:
  - path: model-volume.yaml

images:
  - name: stereo-rcnn
    newTag: latest
