apiVersion: apps/v1
kind: Deployment
metadata:
  name: stereo-rcnn
spec:
  template:
    spec:
      containers:
        - name: detector
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: stereo-rcnn-models, readOnly: true}
