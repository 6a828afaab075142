apiVersion: v1
kind: Service
metadata:
  name: stereo-rcnn
spec:
  type: ClusterIP
  selector: {}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
