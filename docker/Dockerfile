# Gantry services (sim, perception, grasp, motion): numpy, OpenCV, onnxruntime — no torch.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY bench ./bench
RUN pip install --no-cache-dir . && python -c "import services.grasp, services.perception; import sys; assert 'torch' not in sys.modules"
# Mount points the service user writes (a new named volume takes the image folder's owner):
# compose's provision writes credentials and keys there as user 1000.
RUN mkdir -p /data /zenoh /trainer-keys /public-keys /run/zenoh \
    && chown 1000:1000 /data /zenoh /trainer-keys /public-keys /run/zenoh
USER 1000:1000
