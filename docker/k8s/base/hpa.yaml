# CPU-bound inference: scale on CPU use relative to the request (= the thread budget).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: stereo-rcnn
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: stereo-rcnn
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
