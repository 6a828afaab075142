# Voluntary disruptions (node drains, upgrades) keep at least one detector serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: stereo-rcnn
spec:
  minAvailable: 1
  selector:
    matchLabels: {}
