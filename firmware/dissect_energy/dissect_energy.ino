// dissect energy switch: a thin shell over the protocol core (firmware/core/src/de_protocol.c).
// The core decides; this file only moves bytes, reads the pedal, and writes the two outputs.
//
// Build, from firmware/: arduino-cli compile --fqbn arduino:avr:uno --library core dissect_energy
// (or install firmware/core as a library in the Arduino IDE). Pins below are ours: change them to
// match your wiring. The relays must be wired so that LOW (the state at reset) is energy off.

#include <de_protocol.h>
#ifdef __AVR__
#include <avr/wdt.h>  // hardware watchdog: a hung sketch resets the board, and reset is energy off
#endif

static const uint8_t PEDAL_PIN = 2;      // console pedal, to ground when pressed
static const uint8_t MONOPOLAR_PIN = 7;  // relay in parallel with the monopolar pedal contact
static const uint8_t BIPOLAR_PIN = 8;    // relay in parallel with the bipolar pedal contact
static const bool LEGACY_PROTOCOL = true; // accept the seed's R/H/L bytes until the first safe frame

static de_core core;

static void write_outputs() {
  de_outputs o = de_get_outputs(&core);
  // Off first, so the two relays are never closed together, not even for one instruction.
  if (!o.monopolar) digitalWrite(MONOPOLAR_PIN, LOW);
  if (!o.bipolar) digitalWrite(BIPOLAR_PIN, LOW);
  if (o.monopolar) digitalWrite(MONOPOLAR_PIN, HIGH);
  if (o.bipolar) digitalWrite(BIPOLAR_PIN, HIGH);
}

void setup() {
  digitalWrite(MONOPOLAR_PIN, LOW);
  digitalWrite(BIPOLAR_PIN, LOW);
  pinMode(MONOPOLAR_PIN, OUTPUT);
  pinMode(BIPOLAR_PIN, OUTPUT);
  pinMode(PEDAL_PIN, INPUT_PULLUP);
  de_init(&core, LEGACY_PROTOCOL, millis());
  Serial.begin(57600);
#ifdef __AVR__
  wdt_enable(WDTO_60MS);
#endif
}

void loop() {
  uint8_t reply[DE_REPLY_MAX];
#ifdef __AVR__
  wdt_reset();
#endif
  de_set_pedal(&core, digitalRead(PEDAL_PIN) == LOW);
  while (Serial.available() > 0) {
    size_t n = de_receive(&core, (uint8_t)Serial.read(), millis(), reply, sizeof reply);
    if (n > 0) Serial.write(reply, n);
    write_outputs();
  }
  de_tick(&core, millis());
  write_outputs();
}
