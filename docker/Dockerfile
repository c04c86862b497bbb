# tiltsil (bridge, autopilot, missions) -- build from the repository root:
#   docker build -f docker/Dockerfile -t tiltsil .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/tiltsil
COPY . /opt/tiltsil
RUN pip install . \
 && python -c "import tiltsil.bridge.session, tiltsil.vehicle_model.simulator, tiltsil.logs.replay" \
 && useradd --create-home tiltsil
USER tiltsil
# numba compiles the physics on first use; warm its cache into the image layer of the user
RUN python -c "from tiltsil.config import load_vehicle; from tiltsil.vehicle_model.simulator import Simulator; s = Simulator(load_vehicle('paper_pil')); s.advance(4000)" || true

EXPOSE 4560
ENTRYPOINT ["tiltsil"]
CMD ["bridge", "--help"]
