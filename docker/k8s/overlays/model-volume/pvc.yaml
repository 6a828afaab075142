apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: stereo-rcnn-models
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 1Gi}
