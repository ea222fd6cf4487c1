<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="ammr_wheel_drive"
  guid="{7d3b2a52-6f0e-4a39-9a3c-2c1e5b8f4d10}"
  description="One AMMR wheel drive: the motor controller's velocity loop at the wheel shaft (first order, acceleration limited), load torque shown in the current. Same model as plant_models/physics/drive.py."
  generationTool="ammr-hil plant_models/fmu.py"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">

  <CoSimulation
    modelIdentifier="ammr_wheel_drive"
    needsExecutionTool="false"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="false"
    canSerializeFMUstate="false"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="ammr_wheel_drive.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="rad/s"><BaseUnit s="-1" rad="1"/></Unit>
    <Unit name="rad/s2"><BaseUnit s="-2" rad="1"/></Unit>
    <Unit name="N.m"><BaseUnit kg="1" m="2" s="-2"/></Unit>
    <Unit name="A"><BaseUnit A="1"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="kg.m2"><BaseUnit kg="1" m="2"/></Unit>
    <Unit name="N.m/A"><BaseUnit kg="1" m="2" s="-2" A="-1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="1" stepSize="0.001"/>

  <!-- Parameter start values are the default robot's (firmware_spec/robot.toml); the host sets
       them from the robot file in use. tests/test_fmu.py checks they agree. -->
  <ModelVariables>
    <!-- index 1 -->
    <ScalarVariable name="speed_target_rad_s" valueReference="0" causality="input" variability="continuous"
                    description="Commanded wheel speed">
      <Real unit="rad/s" start="0"/>
    </ScalarVariable>
    <!-- index 2 -->
    <ScalarVariable name="load_nm" valueReference="1" causality="input" variability="continuous"
                    description="Load torque at the wheel">
      <Real unit="N.m" start="0"/>
    </ScalarVariable>
    <!-- index 3 -->
    <ScalarVariable name="speed_rad_s" valueReference="2" causality="output" variability="continuous"
                    description="Wheel speed">
      <Real unit="rad/s"/>
    </ScalarVariable>
    <!-- index 4 -->
    <ScalarVariable name="current_a" valueReference="3" causality="output" variability="continuous"
                    description="Motor current">
      <Real unit="A"/>
    </ScalarVariable>
    <!-- index 5 -->
    <ScalarVariable name="time_constant_s" valueReference="4" causality="parameter" variability="fixed"
                    initial="exact" description="Velocity loop time constant">
      <Real unit="s" start="0.04" min="0"/>
    </ScalarVariable>
    <!-- index 6 -->
    <ScalarVariable name="max_accel_rad_s2" valueReference="5" causality="parameter" variability="fixed"
                    initial="exact" description="Acceleration limit (the drive's torque limit)">
      <Real unit="rad/s2" start="80.0" min="0"/>
    </ScalarVariable>
    <!-- index 7 -->
    <ScalarVariable name="inertia_kg_m2" valueReference="6" causality="parameter" variability="fixed"
                    initial="exact" description="Inertia reflected to the wheel">
      <Real unit="kg.m2" start="0.16" min="0"/>
    </ScalarVariable>
    <!-- index 8 -->
    <ScalarVariable name="nm_per_a" valueReference="7" causality="parameter" variability="fixed"
                    initial="exact" description="Wheel torque per motor current: Kt * gear ratio">
      <Real unit="N.m/A" start="1.8" min="0"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="3" dependencies=""/>
      <Unknown index="4" dependencies=""/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="3" dependencies=""/>
      <Unknown index="4" dependencies=""/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
