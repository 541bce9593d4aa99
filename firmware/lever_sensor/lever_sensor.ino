// lever-flow lever sensor: the lever's potentiometer on A0, streamed over USB serial (docs/hardware.md).
//
//   115200 baud, 8N1.  Every 10 ms (100 Hz):  L,<millis>,<adc>\r\n   (adc 0..1023)
//   A line "?" is answered with:             ID,lever-flow-lever,1\r\n
//   Any other line is ignored (the emulator's "P,<x>,<y>,<angle>" included).
//
// Wiring: potentiometer ends to 5V and GND, wiper to A0. The adc -> rad calibration lives in the
// hardware config (adc_zero, rad_per_count), not here, so re-calibrating never needs a re-flash.

const unsigned long PERIOD_MS = 10;
const int SENSOR_PIN = A0;
const char IDENTITY[] = "ID,lever-flow-lever,1";

char line[32];
unsigned int lineLength = 0;
unsigned long nextSample = 0;

void setup() {
  Serial.begin(115200);
  nextSample = millis();
}

void answer(const char *received) {
  if (strcmp(received, "?") == 0) {
    Serial.print(IDENTITY);
    Serial.print("\r\n");
  }
}

void readCommands() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\n' || c == '\r') {
      line[lineLength] = '\0';
      if (lineLength > 0) {
        answer(line);
      }
      lineLength = 0;
    } else if (lineLength < sizeof(line) - 1) {
      line[lineLength++] = c;
    }  // an over-long line is cut short: it matches nothing and is ignored
  }
}

void loop() {
  readCommands();
  unsigned long now = millis();
  if ((long)(now - nextSample) >= 0) {
    nextSample += PERIOD_MS;
    if ((long)(now - nextSample) > (long)PERIOD_MS) {
      nextSample = now + PERIOD_MS;  // fell behind: restart the schedule, never burst
    }
    int adc = analogRead(SENSOR_PIN);
    Serial.print("L,");
    Serial.print(now);
    Serial.print(',');
    Serial.print(adc);
    Serial.print("\r\n");
  }
}
