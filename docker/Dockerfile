# Gantry services (sim, perception, grasp, motion): numpy, OpenCV, onnxruntime — no torch.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY bench ./bench
RUN pip install --no-cache-dir . && python -c "import services.grasp, services.perception; import sys; assert 'torch' not in sys.modules"
USER 1000:1000
