# The base: a Deployment of the serving image, its Service, HorizontalPodAutoscaler, PodDisruptionBudget
# and the ConfigMap of its settings. Rendered through ../kustomization.yaml (docs/SCALING.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/name: stereo-rcnn
      app.kubernetes.io/component: detector
    includeSelectors: true

resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml

# The STEREO_RCNN_* settings of service/settings.py (docs/SERVICE.md). The generated name carries a
# hash of the contents, so that changing a setting rolls the pods. Keep the Deployment's CPU
# requests/limits at STEREO_RCNN_WORKERS x STEREO_RCNN_THREADS (tests/k8s checks it).
configMapGenerator:
  - name: stereo-rcnn-settings
    literals:
      - STEREO_RCNN_HOST=0.0.0.0
      - STEREO_RCNN_PORT=8000
      - STEREO_RCNN_WORKERS=1
      - STEREO_RCNN_THREADS=2
      - STEREO_RCNN_INTER_OP_THREADS=1
      - STEREO_RCNN_MAX_CONCURRENT=1
      - STEREO_RCNN_MAX_QUEUE=8
      - STEREO_RCNN_RETRY_AFTER_S=1
      - STEREO_RCNN_LOG_LEVEL=info
